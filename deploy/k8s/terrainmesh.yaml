# terrainmesh on Kubernetes: the stateful core (zenoh router, ingest, merger) as a
# one-replica StatefulSet with a persistent volume, reconstruction workers as a Deployment,
# scaled on ingest's dispatch queue depth. Image: localhost/terrainmesh:latest, built by
# deploy/up.sh (push it to the cluster's registry and change `image` to use it).
#
# Validated offline against the Kubernetes 1.37 OpenAPI schemas (strict: no unknown
# fields) by deploy/k8s/validate.sh, which .ci/run calls; not run on a cluster here.
# Secured like deploy/compose.yaml: the Secret `terrainmesh-secrets` holds what
# `terrainmesh deploy acl --fleet deploy/k8s/fleet.toml` writes (see that file); the router
# speaks TLS only with mutual TLS, passwords and the fleet's access control, and the map
# server wants a bearer token from http-tokens.txt (the merger's metrics are on :9101).
apiVersion: v1
kind: Service
metadata:
  name: terrainmesh-router
  labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
spec:
  selector: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
---
apiVersion: v1
kind: Service
metadata:
  name: terrainmesh-http
  labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
spec:
  selector: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
  ports:
    - {name: http, port: 8080, targetPort: http, protocol: TCP}
    - {name: ingest-metrics, port: 9100, targetPort: ingest-metrics, protocol: TCP}
    - {name: merger-metrics, port: 9101, targetPort: merger-metrics, protocol: TCP}
---
# The core: one pod, so that ingest and the merger reach the router over loopback and share
# one volume (each keeps its own directory on it). One replica only: ingest's journal and
# the merger's maps are single-writer state.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: terrainmesh-core
  labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
spec:
  serviceName: terrainmesh-router
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
  template:
    metadata:
      labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: core}
    spec:
      # SIGTERM reaches every service (PID 1 in its container); ingest and the merger flush
      # and exit 0 well within this.
      terminationGracePeriodSeconds: 60
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: localhost/terrainmesh:latest
          args: ["router", "--zenoh-config", "/etc/terrainmesh/secrets/router.json5"]
          ports: [{name: zenoh, containerPort: 7447}]
          volumeMounts: [{name: secrets, mountPath: /etc/terrainmesh/secrets, readOnly: true}]
          readinessProbe: {tcpSocket: {port: zenoh}, periodSeconds: 5}
          resources: {requests: {cpu: 250m, memory: 128Mi}, limits: {memory: 512Mi}}
        - name: ingest
          image: localhost/terrainmesh:latest
          args: ["service", "ingest", "--connect", "tls/127.0.0.1:7447",
                 "--zenoh-config", "/etc/terrainmesh/secrets/ingest.json5",
                 "--state", "/var/lib/terrainmesh/ingest", "--metrics-addr", "0.0.0.0:9100"]
          ports: [{name: ingest-metrics, containerPort: 9100}]
          volumeMounts:
            - {name: state, mountPath: /var/lib/terrainmesh}
            - {name: secrets, mountPath: /etc/terrainmesh/secrets, readOnly: true}
          livenessProbe: {httpGet: {path: /healthz, port: ingest-metrics}, periodSeconds: 10}
          readinessProbe: {httpGet: {path: /readyz, port: ingest-metrics}, periodSeconds: 5}
          resources: {requests: {cpu: 500m, memory: 512Mi}, limits: {memory: 2Gi}}
        - name: merger
          image: localhost/terrainmesh:latest
          args: ["service", "merger", "--connect", "tls/127.0.0.1:7447",
                 "--zenoh-config", "/etc/terrainmesh/secrets/merger.json5",
                 "--http", "0.0.0.0:8080", "--http-tokens", "/etc/terrainmesh/secrets/http-tokens.txt",
                 "--metrics-addr", "0.0.0.0:9101", "--state", "/var/lib/terrainmesh/merger"]
          ports: [{name: http, containerPort: 8080}, {name: merger-metrics, containerPort: 9101}]
          volumeMounts:
            - {name: state, mountPath: /var/lib/terrainmesh}
            - {name: secrets, mountPath: /etc/terrainmesh/secrets, readOnly: true}
          livenessProbe: {httpGet: {path: /healthz, port: merger-metrics}, periodSeconds: 10}
          readinessProbe: {httpGet: {path: /readyz, port: merger-metrics}, periodSeconds: 5}
          # The merged maps live in memory (about 780 MB at 5,040 stacked keyframes).
          resources: {requests: {cpu: "1", memory: 1Gi}, limits: {memory: 8Gi}}
      # Readable by the services' group only (fsGroup), never by other users.
      volumes:
        - {name: secrets, secret: {secretName: terrainmesh-secrets, defaultMode: 0440}}
  volumeClaimTemplates:
    - metadata: {name: state}
      spec:
        accessModes: [ReadWriteOnce]
        resources: {requests: {storage: 20Gi}}
---
# Stateless reconstruction workers: any number, found by ingest through their liveliness
# tokens; a worker stopped mid-job has it redispatched.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: terrainmesh-worker
  labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: worker}
spec:
  replicas: 3
  selector:
    matchLabels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: worker}
  template:
    metadata:
      labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: worker}
    spec:
      terminationGracePeriodSeconds: 60
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      volumes:
        - {name: secrets, secret: {secretName: terrainmesh-secrets, defaultMode: 0440}}
      containers:
        - name: reconstruct
          image: localhost/terrainmesh:latest
          args: ["service", "reconstruct", "--zenoh-config", "/etc/terrainmesh/secrets/worker.json5",
                 "--metrics-addr", "0.0.0.0:9100"]
          ports: [{name: metrics, containerPort: 9100}]
          volumeMounts: [{name: secrets, mountPath: /etc/terrainmesh/secrets, readOnly: true}]
          livenessProbe: {httpGet: {path: /healthz, port: metrics}, periodSeconds: 10}
          readinessProbe: {httpGet: {path: /readyz, port: metrics}, periodSeconds: 5}
          resources: {requests: {cpu: "1", memory: 512Mi}, limits: {memory: 2Gi}}
---
# Workers follow ingest's queue: `terrainmesh_dispatch_queue_depth` (keyframes waiting for
# a worker, from ingest's /metrics) as an External metric, which needs a metrics adapter
# (e.g. prometheus-adapter with an `externalRules` entry for that series). About 4 waiting
# keyframes per worker; slow scale-down so a burst does not thrash.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: terrainmesh-worker
  labels: {app.kubernetes.io/name: terrainmesh, app.kubernetes.io/component: worker}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: terrainmesh-worker}
  minReplicas: 1
  maxReplicas: 32
  metrics:
    - type: External
      external:
        metric: {name: terrainmesh_dispatch_queue_depth}
        target: {type: AverageValue, averageValue: "4"}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 2, periodSeconds: 60}]
