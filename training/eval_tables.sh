#!/usr/bin/env bash
# The paper-style tables of the held-out test areas (never seen in training; see
# make_data.sh): SD-tri, Init and Refine at 500/1000/2000/4000 points, noiseless and SLAM
# noise. Writes one JSON per run under $OUT and prints a markdown table of l2 / l3.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${TRAINING_DATA:-training/data}
OUT=${EVAL_OUT:-training/runs/eval}
TM=target/release/terrainmesh
mkdir -p "$OUT"
for f in autzen-test france-test procedural-3; do
  for noise in none slam; do
    seq="$DATA/flights/$f-$noise"
    [ -d "$seq" ] || { echo "skipping $seq (not rendered)" >&2; continue; }
    for n in 500 1000 2000 4000; do
      json="$OUT/$f-$noise-$n.json"
      [ -f "$json" ] || "$TM" eval --dataset "$seq" --methods sdtri,init,refine --points "$n" --json "$json" > /dev/null
    done
  done
done
python3 - "$OUT" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
print("| flight | noise | method | l2 @500 | @1000 | @2000 | @4000 | l3 @500 | @1000 | @2000 | @4000 |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for f in ["autzen-test", "france-test", "procedural-3"]:
    for noise in ["none", "slam"]:
        runs = {n: out / f"{f}-{noise}-{n}.json" for n in (500, 1000, 2000, 4000)}
        if not all(p.exists() for p in runs.values()):
            continue
        res = {n: json.loads(p.read_text()) for n, p in runs.items()}
        for key, label in [("sdtri", "SD-tri"), ("init_1024", "Init 1024"), ("refine_1024", "Refine 1024")]:
            l2 = " | ".join(f"{res[n][key]['l1_m']:.2f}" for n in runs)
            l3 = " | ".join(f"{res[n][key]['chamfer_m2']:.2f}" for n in runs)
            print(f"| {f} ({res[500]['frames']} frames) | {noise} | {label} | {l2} | {l3} |")
        i, r = res[1000]["init_1024"], res[1000]["refine_1024"]
        print(f"| | | Refine vs Init @1000 | {100 * (1 - r['l1_m'] / i['l1_m']):.0f} % l2 | | | | {100 * (1 - r['chamfer_m2'] / i['chamfer_m2']):.0f} % l3 | | | |")
PY
