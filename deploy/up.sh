#!/usr/bin/env bash
# Proves the container deployment runs, end to end, on this machine with podman:
# builds the image without any container registry (a debootstrap Debian base and the
# binary cargo built here), writes the fleet's secrets (deploy/fleet.toml ->
# deploy/secrets: TLS, passwords, access control, HTTP tokens), starts deploy/compose.yaml (router, ingest, merger, 3 workers,
# each a separate container), replays a rendered flight into it from the host, downloads
# the map (GLB and 3D Tiles), then stops every container with SIGTERM and checks that each
# exited 0 (a graceful drain; PID 1 in each container is terrainmesh itself).
#   deploy/up.sh            (TERRAINMESH_WORKERS=3 FRAMES=20, host ports TERRAINMESH_ZENOH_PORT,
#                            TERRAINMESH_HTTP_PORT, TERRAINMESH_*_METRICS_PORT; needs podman, podman-compose,
#                            runc, debootstrap: Debian packages)
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$repo/deploy/podman/containers.conf}"
export TERRAINMESH_WORKERS="${TERRAINMESH_WORKERS:-3}"
# Host ports the compose file publishes (the same variables; see deploy/compose.yaml).
export TERRAINMESH_ZENOH_PORT="${TERRAINMESH_ZENOH_PORT:-7447}"
export TERRAINMESH_HTTP_PORT="${TERRAINMESH_HTTP_PORT:-8080}"
export TERRAINMESH_INGEST_METRICS_PORT="${TERRAINMESH_INGEST_METRICS_PORT:-9100}"
export TERRAINMESH_MERGER_METRICS_PORT="${TERRAINMESH_MERGER_METRICS_PORT:-9101}"
frames="${FRAMES:-20}"
project=terrainmesh-deploy
compose=(podman-compose -p "$project" -f deploy/compose.yaml)
work="$(mktemp -d)"
say() { printf '[deploy/up.sh %s] %s\n' "$(date +%T)" "$*"; }
cleanup() { "${compose[@]}" down -v >/dev/null 2>&1 || true; }
trap cleanup EXIT

say "building terrainmesh (cargo, release) and the image"
cargo build --release --bin terrainmesh --quiet
mkdir -p target/container
strip -o target/container/terrainmesh target/release/terrainmesh
deploy/base-image.sh
podman build --quiet -f docker/Dockerfile -t localhost/terrainmesh:latest . >/dev/null
say "image localhost/terrainmesh:latest: $(podman image inspect localhost/terrainmesh:latest --format '{{.Size}}') bytes"

say "fleet secrets: deploy/fleet.toml -> deploy/secrets (kept across runs)"
target/release/terrainmesh deploy acl --fleet deploy/fleet.toml --out deploy/secrets >/dev/null
token="$(awk '$1 == "ops" {print $2}' deploy/secrets/http-tokens.txt)"
auth=(-H "Authorization: Bearer $token")

say "starting deploy/compose.yaml with $TERRAINMESH_WORKERS workers"
"${compose[@]}" up -d >/dev/null
for _ in $(seq 1 120); do
  live="$(curl -sf 127.0.0.1:$TERRAINMESH_INGEST_METRICS_PORT/metrics | awk '/^terrainmesh_workers_live /{print $2}')" || live=""
  ready="$(curl -sf 127.0.0.1:$TERRAINMESH_MERGER_METRICS_PORT/readyz)" || ready=""
  [ "$ready" = ready ] && [ "${live:-0}" = "$TERRAINMESH_WORKERS" ] && break
  sleep 1
done
say "merger /readyz: ${ready:-not ready}; workers live at ingest: ${live:-0}"
[ "$ready" = ready ] && [ "${live:-0}" = "$TERRAINMESH_WORKERS" ]
podman ps --filter "label=io.podman.compose.project=$project" --format '  {{.Names}}  {{.Status}}'

target/release/terrainmesh dataset render --scene procedural --seed 3 --frames "$frames" --out "$work/flight" >/dev/null 2>&1
say "refused without credentials: the map server (401) and plain TCP to the router"
code="$(curl -s -o /dev/null -w '%{http_code}' 127.0.0.1:$TERRAINMESH_HTTP_PORT/maps)"
[ "$code" = 401 ] || { say "GET /maps without a token: $code"; exit 1; }
if timeout 20 target/release/terrainmesh replay "$work/flight" --map deploy --drone intruder \
     --connect tcp/127.0.0.1:$TERRAINMESH_ZENOH_PORT --max-attempts 1 >/dev/null 2>&1; then
  say "a plain-TCP drone got in"; exit 1
fi

say "replaying a $frames-keyframe procedural flight into tls/127.0.0.1:$TERRAINMESH_ZENOH_PORT as drone-1"
target/release/terrainmesh replay "$work/flight" --map deploy --drone drone-1 --rate 0 \
  --connect tls/127.0.0.1:$TERRAINMESH_ZENOH_PORT --zenoh-config deploy/secrets/drone-1.json5 \
  --geodetic-origin 52.0,4.37,45 2>/dev/null | tail -1
for _ in $(seq 1 180); do
  kf="$(curl -sf "${auth[@]}" 127.0.0.1:$TERRAINMESH_HTTP_PORT/maps/deploy | python3 -c 'import json,sys; d=json.load(sys.stdin); print(d["keyframes"] if d["pending"] == 0 else -1)')" || kf=""
  [ "$kf" = "$frames" ] && break
  sleep 1
done
[ "$kf" = "$frames" ] || { say "the map did not reach $frames keyframes (last: ${kf:-none})"; exit 1; }
curl -sf "${auth[@]}" 127.0.0.1:$TERRAINMESH_HTTP_PORT/maps/deploy | python3 -c 'import json,sys; d=json.load(sys.stdin); print("  map deploy: %d keyframes, %d vertices, %d faces, origin %s" % (d["keyframes"], d["vertices"], d["faces"], d["geodetic_origin"]))'
curl -sf "${auth[@]}" -o "$work/deploy.glb" 127.0.0.1:$TERRAINMESH_HTTP_PORT/maps/deploy/mesh.glb
curl -sf "${auth[@]}" -o "$work/tileset.json" 127.0.0.1:$TERRAINMESH_HTTP_PORT/maps/deploy/tileset.json
[ "$(head -c 4 "$work/deploy.glb")" = glTF ]
say "downloaded mesh.glb ($(stat -c %s "$work/deploy.glb") bytes) and tileset.json ($(stat -c %s "$work/tileset.json") bytes)"
curl -sf "${auth[@]}" 127.0.0.1:$TERRAINMESH_HTTP_PORT/maps/deploy/frames | python3 -c 'import collections,json,sys; c=collections.Counter(f.get("worker_id","(failed)") for f in json.load(sys.stdin)); print("  keyframes per worker:", dict(sorted(c.items())))'


say "stopping every container with SIGTERM"
t0=$(date +%s)
"${compose[@]}" stop >/dev/null
failed=0
for c in $(podman ps -a --filter "label=io.podman.compose.project=$project" --format '{{.Names}}'); do
  code="$(podman inspect "$c" --format '{{.State.ExitCode}}')"
  echo "  $c exited $code"
  [ "$code" = 0 ] || failed=1
done
say "all stopped in $(( $(date +%s) - t0 )) s"
[ "$failed" = 0 ] || { say "a service did not exit 0 on SIGTERM"; exit 1; }
say "OK"
