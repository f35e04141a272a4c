#!/usr/bin/env bash
# bench-soak against the split topology: a router, ingest, the merger and 3 workers as
# separate processes (loopback), sampling the merger process's resident memory.
#   bash examples/soak-split.sh [MINUTES]      (after cargo build --release)
# Prints the soak JSON, then the merger's VmRSS (MiB) at start, middle and end, and its
# growth per applied keyframe (KiB).
set -euo pipefail
cd "$(dirname "$0")/.."
minutes="${1:-5}"
bin=./target/release/terrainmesh
dir="$(mktemp -d)"
port=$((20000 + RANDOM % 20000))
router="tcp/127.0.0.1:$port"
pids=()
cleanup() { kill "${pids[@]}" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$dir"; }
trap cleanup EXIT
"$bin" router --listen "$router" >"$dir/router.log" 2>&1 & pids+=($!)
sleep 0.5
"$bin" service ingest --connect "$router" --state "$dir/ingest" >"$dir/ingest.log" 2>&1 & pids+=($!)
"$bin" service merger --connect "$router" --http 127.0.0.1:0 --state "$dir/merger" >"$dir/merger.out" 2>"$dir/merger.log" & merger=$!; pids+=($merger)
for i in 0 1 2; do
  "$bin" service reconstruct --connect "$router" --id "worker-$i" --method init >"$dir/worker-$i.log" 2>&1 & pids+=($!)
done
for _ in $(seq 100); do grep -q "merger http://" "$dir/merger.out" 2>/dev/null && break; sleep 0.1; done
http="$(sed -n 's|^merger http://||p' "$dir/merger.out")"
sleep 2
rss() { awk '/VmRSS/ {printf "%.1f", $2 / 1024}' "/proc/$merger/status"; }
r0="$(rss)"
( sleep "$(echo "$minutes * 30" | bc)"; rss >"$dir/rss-mid" ) &
"$bin" bench-soak --connect "$router" --http "$http" --minutes "$minutes" --json | tee "$dir/soak.json"
r1="$(rss)"
n="$(python3 -c "import json,sys; print(json.load(open('$dir/soak.json'))['keyframes_applied'])")"
echo "merger VmRSS MiB: start $r0, middle $(cat "$dir/rss-mid" 2>/dev/null || echo n/a), end $r1; growth $(python3 -c "print(round(($r1 - $r0) * 1024 / $n, 1))") KiB per keyframe"
