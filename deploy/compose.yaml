# terrainmesh as separate processes (the split topology of the README's "Deployment"):
# a plain zenoh router, ingest and the merger each with their own durable state, and a
# horizontally scaled pool of reconstruction workers.
#   docker compose -f deploy/compose.yaml up --scale worker=4
# Drones connect to tcp/HOST:7447; the map is at http://HOST:8080/maps. SIGTERM (docker
# stop) drains every service: workers finish the jobs they hold before leaving.
# Not yet run in this repository's CI (see issue 12).
services:
  router:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
  ingest:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["service", "ingest", "--connect", "tcp/router:7447", "--state", "/var/lib/terrainmesh/ingest", "--metrics-addr", "0.0.0.0:9100"]
    volumes: ["ingest:/var/lib/terrainmesh/ingest"]
    depends_on: [router]
  merger:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["service", "merger", "--connect", "tcp/router:7447", "--http", "0.0.0.0:8080", "--state", "/var/lib/terrainmesh/merger"]
    ports: ["8080:8080"]
    volumes: ["merger:/var/lib/terrainmesh/merger"]
    depends_on: [router]
  worker:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["service", "reconstruct", "--connect", "tcp/router:7447", "--metrics-addr", "0.0.0.0:9100"]
    depends_on: [router]
    stop_grace_period: 60s
    deploy:
      replicas: 2
volumes:
  ingest: {}
  merger: {}
