#!/usr/bin/env bash
# The global map's held-out sweep: procedural scene 8101 at 35 / 70 / 100 / 150 m nadir and
# 100 m tilted 15 / 30 degrees, and Autzen's LiDAR at 70 m, 60 keyframes each, SLAM noise,
# 1000 points, refine workers; `eval --merge` at --every 1, 2, 5 and 10 with the fill, and at
# 2 and 5 without it too (`--no-fill`). Then prints the tables (examples/merge_table.py).
#   bash examples/merge-sweep.sh [OUT]      (after cargo build --release, or TERRAINMESH_BIN=...; about 25 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
T=${TERRAINMESH_BIN:-./target/release/terrainmesh}
D=${TERRAINMESH_DATA:-../shared/data}
S=${1:-target/merge-sweep}
mkdir -p "$S"
for spec in a35-p0 a70-p0 a100-p0 a150-p0 a100-p15 a100-p30; do
  alt=${spec#a}; alt=${alt%-p*}; pitch=${spec#*-p}
  [ -d "$S/p8101-$spec" ] || $T dataset render --scene procedural --seed 8101 --out "$S/p8101-$spec" \
    --frames 60 --altitude-m "$alt" --pitch-deg "$pitch" --noise slam --points 1000 >/dev/null
done
if [ -f "$D/autzen/autzen_trim.laz" ]; then
  [ -d "$S/autzen-a70-p0" ] || $T dataset render --las "$D/autzen/autzen_trim.laz" --ortho "$D/autzen/autzen.jpg" \
    --out "$S/autzen-a70-p0" --frames 60 --altitude-m 70 --heading-deg 45 --noise slam --points 1000 --seed 5 >/dev/null
else
  echo "skipping Autzen: no $D/autzen (set TERRAINMESH_DATA)" >&2
fi
for f in "$S"/p8101-a* "$S"/autzen-a*; do
  [ -d "$f" ] || continue
  for every in 1 2 5 10; do
    fills=(fill); [ "$every" = 2 ] || [ "$every" = 5 ] && fills=(fill nofill)
    for fill in "${fills[@]}"; do
      extra=(); [ "$fill" = nofill ] && extra=(--no-fill)
      out="$f-e$every-$fill.json"
      [ -f "$out" ] || $T eval --dataset "$f" --merge --every "$every" --methods refine "${extra[@]}" \
        --json "$out" >"$f-e$every-$fill.txt" 2>&1
    done
  done
done
python3 examples/merge_table.py "$S"
