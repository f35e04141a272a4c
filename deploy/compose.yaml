# terrainmesh as separate processes in containers (the split topology of the README's
# "Deployment"): a plain zenoh router, ingest and the merger each with their own durable
# state (named volumes), and a horizontally scaled pool of reconstruction workers.
# Run it with deploy/up.sh (builds the image without any registry, starts this with 3
# workers, replays a flight, downloads the map, stops everything with SIGTERM), or:
#   TERRAINMESH_WORKERS=3 podman-compose -f deploy/compose.yaml up -d
# Secured by default (the README's "Securing a deployment"): deploy/secrets must first be
# written by `terrainmesh deploy acl --fleet deploy/fleet.toml --out deploy/secrets`
# (deploy/up.sh does). The router speaks TLS only, with mutual TLS, user/password
# authentication and the fleet's access control (each service, drone and viewer only the
# zenoh messages of its role); the map server wants a bearer token from http-tokens.txt.
# Drones connect to tls/HOST:7447 with their deploy/secrets/DRONE.json5; the map is at
# http://HOST:8080/ (open that page as http://HOST:8080/#access_token=TOKEN); metrics of
# ingest on :9100 and of the merger on :9101. Where they are published is set from the
# environment: TERRAINMESH_BIND (the router and the map server, default 0.0.0.0: every
# interface), TERRAINMESH_METRICS_BIND (the metrics, default 127.0.0.1), and the host ports
# TERRAINMESH_ZENOH_PORT (7447), TERRAINMESH_HTTP_PORT (8080),
# TERRAINMESH_INGEST_METRICS_PORT (9100), TERRAINMESH_MERGER_METRICS_PORT (9101).
# `stop` sends SIGTERM to every service (PID 1 in its container): workers finish the jobs
# they hold, then every service exits 0.
x-secrets: &secrets ["./secrets:/etc/terrainmesh/secrets:ro"]
services:
  router:
    image: localhost/terrainmesh:latest
    command: ["router", "--zenoh-config", "/etc/terrainmesh/secrets/router.json5"]
    ports: ["${TERRAINMESH_BIND:-0.0.0.0}:${TERRAINMESH_ZENOH_PORT:-7447}:7447"]
    volumes: *secrets
  ingest:
    image: localhost/terrainmesh:latest
    command: ["service", "ingest", "--zenoh-config", "/etc/terrainmesh/secrets/ingest.json5", "--state", "/var/lib/terrainmesh/ingest", "--metrics-addr", "0.0.0.0:9100"]
    ports: ["${TERRAINMESH_METRICS_BIND:-127.0.0.1}:${TERRAINMESH_INGEST_METRICS_PORT:-9100}:9100"]
    volumes: ["ingest:/var/lib/terrainmesh/ingest", "./secrets:/etc/terrainmesh/secrets:ro"]
    depends_on: [router]
  merger:
    image: localhost/terrainmesh:latest
    command: ["service", "merger", "--zenoh-config", "/etc/terrainmesh/secrets/merger.json5", "--http", "0.0.0.0:8080", "--http-tokens", "/etc/terrainmesh/secrets/http-tokens.txt", "--metrics-addr", "0.0.0.0:9101", "--state", "/var/lib/terrainmesh/merger"]
    ports:
      - "${TERRAINMESH_BIND:-0.0.0.0}:${TERRAINMESH_HTTP_PORT:-8080}:8080"
      - "${TERRAINMESH_METRICS_BIND:-127.0.0.1}:${TERRAINMESH_MERGER_METRICS_PORT:-9101}:9101"
    volumes: ["merger:/var/lib/terrainmesh/merger", "./secrets:/etc/terrainmesh/secrets:ro"]
    depends_on: [router]
  worker:
    image: localhost/terrainmesh:latest
    command: ["service", "reconstruct", "--zenoh-config", "/etc/terrainmesh/secrets/worker.json5", "--metrics-addr", "0.0.0.0:9100"]
    volumes: *secrets
    depends_on: [router]
    stop_grace_period: 60s
    # podman-compose 1.0.3 reads replicas and ignores --scale; docker compose takes either.
    deploy:
      replicas: ${TERRAINMESH_WORKERS:-3}
volumes:
  ingest: {}
  merger: {}
