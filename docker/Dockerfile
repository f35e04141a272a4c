# terrainmesh: one image with the `terrainmesh` CLI (all services, replay, datasets).
# Build from the repository root:  docker build -f docker/Dockerfile -t terrainmesh .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bin terrainmesh

FROM debian:bookworm-slim
COPY --from=build /src/target/release/terrainmesh /usr/local/bin/terrainmesh
EXPOSE 7447 8080
# Default: every service in one container, listening on all interfaces.
ENTRYPOINT ["terrainmesh"]
CMD ["run", "--listen", "tcp/0.0.0.0:7447", "--http", "0.0.0.0:8080", "--state", "/var/lib/terrainmesh"]
