# terrainmesh as separate processes: the core (zenoh router, ingest, merger + HTTP, no
# workers) and a horizontally scaled pool of reconstruction workers.
#   docker compose -f deploy/compose.yaml up --scale worker=4
# Drones connect to tcp/HOST:7447; the map is at http://HOST:8080/maps.
services:
  core:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["run", "--workers", "0", "--listen", "tcp/0.0.0.0:7447", "--http", "0.0.0.0:8080", "--state", "/var/lib/terrainmesh"]
    ports: ["7447:7447", "8080:8080"]
    volumes: ["maps:/var/lib/terrainmesh"]
  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["service", "reconstruct", "--connect", "tcp/core:7447"]
    depends_on: [core]
    deploy:
      replicas: 2
volumes:
  maps: {}
