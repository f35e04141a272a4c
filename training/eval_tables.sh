#!/usr/bin/env bash
# The held-out evaluation of the refinement: every test flight rendered by make_data.sh
# (areas never trained on: procedural scene 3 and the test strips of Autzen, France,
# Delft and Sevilla; altitudes 35/70/100/150 m; nadir and 15 degrees tilt; noise none,
# SLAM and SfM-like; 1000 points) through the workers' pipeline: SD-tri, init (the
# paper's closed form), init_tri (the same with the SD-tri prior: what the committed model
# refines), refine (with the keypoint guard, what the workers ship) and refine_raw (the
# network alone). Gains are over the paper's init unless a line says otherwise.
#
#   bash training/eval_tables.sh                 # keyframes without sigmas
#   SIGMA=given bash training/eval_tables.sh     # keyframes with their reported sigmas
#   MODEL=path.onnx EVAL_OUT=dir bash training/eval_tables.sh # another model
#   GUARD_ARGS="--guard-anchor-rel 0.001" EVAL_OUT=dir bash training/eval_tables.sh
#                                                # other guard settings (eval's --guard-* flags)
#   POINTS=250 bash training/eval_tables.sh      # the point-count sweep: the same lanes
#                                                # with 250 or 4000 points (`sweep-*` flights)
#   IMAGE=grey EVAL_OUT=dir bash training/eval_tables.sh  # the image ablation: every image
#                                                # mid grey (eval --image grey); compare with
#                                                # training/ablation_table.py AS_IS_DIR GREY_DIR
#
# Writes one JSON per flight under $OUT and prints a markdown table (l2 = depth L1 in m,
# l3 = Chamfer in m^2, gain = 1 - refine / init) plus the summary the issue asks for.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${TRAINING_DATA:-training/data}
SIGMA=${SIGMA:-none}
POINTS=${POINTS:-1000}
IMAGE=${IMAGE:-as-is}
# 1000 points: the test lanes; 250 or 4000: the same lanes rendered with those counts.
if [ "$POINTS" = 1000 ]; then LANES=test; SUFFIX=""; else LANES=sweep; SUFFIX="-p$POINTS"; fi
OUT=${EVAL_OUT:-training/runs/eval-sigma-$SIGMA$SUFFIX}
TM=target/release/terrainmesh
if { [ -n "${GUARD_ARGS:-}${MODEL:-}" ] || [ "$IMAGE" != as-is ]; } && [ -z "${EVAL_OUT:-}" ]; then
  echo "MODEL, GUARD_ARGS or IMAGE need their own EVAL_OUT (the default folder caches the shipped setting's results)" >&2
  exit 2
fi
mkdir -p "$OUT"
ls -d "$DATA"/flights/$LANES-* > "$OUT/flights.txt"
run_one() {
  # Named test-<lane>.json whichever lanes, so the table below reads both.
  local name; name=$(basename "$1")
  local seq=$1 json="$OUT/test-${name#*-}.json" model=() guard=()
  [ -n "${MODEL:-}" ] && model=(--model "$MODEL")
  [ -n "${GUARD_ARGS:-}" ] && read -r -a guard <<< "$GUARD_ARGS"
  [ -f "$json" ] || "$TM" eval --dataset "$seq" --methods sdtri,init,init_tri,refine,refine_raw --points "$POINTS" \
    --sigma "$SIGMA" --image "$IMAGE" --segmenter none "${model[@]}" "${guard[@]}" --json "$json" \
    > /dev/null 2>&1 || echo "failed: $seq" >&2
}
export -f run_one
export OUT SIGMA TM MODEL GUARD_ARGS POINTS IMAGE
# Two flights at a time (one per core; each evaluation is single-threaded).
xargs -P 2 -I{} bash -c 'run_one "$1"' _ {} < "$OUT/flights.txt"
python3 - "$OUT" <<'PY'
import json, sys, pathlib, re
out = pathlib.Path(sys.argv[1])
rows = []
for p in sorted(out.glob("test-*.json")):
    m = re.match(r"test-(.+)-a(\d+)-p(\d+)-(none|slam|sfm)\.json", p.name)
    if not m:
        continue
    r = json.loads(p.read_text())
    rows.append((m.group(1), int(m.group(2)), int(m.group(3)), m.group(4), r))
rows.sort(key=lambda x: (x[0], x[3], x[1], x[2]))
g = lambda a, b: 100 * (1 - b / a) if a > 0 else 0.0
print(f"sigma: {out.name}")
print("| area | alt m | tilt | noise | frames | SD-tri l2 | init l2 | refine l2 | gain l2 | vs SD-tri l2 | init l3 | refine l3 | gain l3 | guard fallbacks | anchored vertices | raw gain l2 | raw gain l3 |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
# Per method (refine = the shipped pipeline, refine_raw = the network alone): noisy l2 and
# l3 gains, noiseless l2 gains, rows worse than init.
stats = {key: ([], [], [], []) for key in ("refine_1024", "refine_raw_1024")}
vs_sd = {True: [], False: []}  # refine's l2 gain over SD-tri, noiseless / noisy rows
# init_tri's l2 gain over the paper's init, and refine's over init_tri (the init the
# committed model refines), noiseless / noisy rows; absent from JSONs made before init_tri.
tri_vs_init = {True: [], False: []}
vs_tri = {True: [], False: []}
for area, alt, tilt, noise, r in rows:
    i, f, w = r["init_1024"], r["refine_1024"], r["refine_raw_1024"]
    sd = r.get("sdtri", {}).get("l1_m", float("nan"))
    anchored = [fr["refine_1024"].get("guard", {}).get("anchored_vertices", 0) for fr in r["per_frame"]]
    print(f"| {area} | {alt} | {tilt} | {noise} | {r['frames']} | {sd:.3f} | {i['l1_m']:.3f} | {f['l1_m']:.3f} | {g(i['l1_m'], f['l1_m']):+.1f} % | {g(sd, f['l1_m']):+.1f} % | "
          f"{i['chamfer_m2']:.3f} | {f['chamfer_m2']:.3f} | {g(i['chamfer_m2'], f['chamfer_m2']):+.1f} % | {f.get('guard_fallbacks', 0)}/{r['frames']} | "
          f"{sum(anchored) / max(len(anchored), 1):.0f} | {g(i['l1_m'], w['l1_m']):+.1f} % | {g(i['chamfer_m2'], w['chamfer_m2']):+.1f} % |")
    label = f"{area} {alt} m {tilt} deg {noise}"
    vs_sd[noise == "none"].append((g(sd, f["l1_m"]), label))
    if "init_tri_1024" in r:
        t = r["init_tri_1024"]["l1_m"]
        tri_vs_init[noise == "none"].append((g(i["l1_m"], t), label))
        vs_tri[noise == "none"].append((g(t, f["l1_m"]), label))
    for key, (noisy2, noisy3, clean2, lose) in stats.items():
        m = r[key]
        g2, g3 = g(i["l1_m"], m["l1_m"]), g(i["chamfer_m2"], m["chamfer_m2"])
        if noise == "none":
            clean2.append((g2, label))
        else:
            noisy2.append((g2, label))
            noisy3.append((g3, label))
        if m["l1_m"] > i["l1_m"]:
            lose.append(f"{label} ({g2:+.1f} % l2)")
mean = lambda v: sum(x for x, _ in v) / max(len(v), 1)
print()
for key, name in (("refine_1024", "refine (guarded, shipped)"), ("refine_raw_1024", "raw network (refine_raw)")):
    noisy2, noisy3, clean2, lose = stats[key]
    if noisy2:
        print(f"{name}, noisy rows ({len(noisy2)}): mean gain l2 {mean(noisy2):+.1f} % (worst {min(noisy2)[0]:+.1f} %, {min(noisy2)[1]}), "
              f"mean gain l3 {mean(noisy3):+.1f} % (worst {min(noisy3)[0]:+.1f} %, {min(noisy3)[1]})")
    if clean2:
        print(f"{name}, noiseless rows ({len(clean2)}): mean gain l2 {mean(clean2):+.1f} % (worst {min(clean2)[0]:+.1f} %, {min(clean2)[1]}); "
              f"within 5 % of init: {sum(1 for x, _ in clean2 if x >= -5)}/{len(clean2)}")
    print(f"{name}: rows worse than init in l2: {len(lose)}/{len(rows)}" + ("" if not lose else ": " + "; ".join(lose)))
for clean, name in ((True, "noiseless"), (False, "noisy")):
    v = vs_sd[clean]
    if v:
        print(f"refine vs SD-tri, {name} rows ({len(v)}): mean gain l2 {mean(v):+.1f} % (worst {min(v)[0]:+.1f} %, {min(v)[1]}); "
              f"rows worse than SD-tri: {sum(1 for x, _ in v if x < 0)}")
for table, what in ((tri_vs_init, "init_tri vs init (paper)"), (vs_tri, "refine vs init_tri")):
    for clean, name in ((True, "noiseless"), (False, "noisy")):
        v = table[clean]
        if v:
            print(f"{what}, {name} rows ({len(v)}): mean gain l2 {mean(v):+.1f} % (worst {min(v)[0]:+.1f} %, {min(v)[1]}); "
                  f"rows worse: {sum(1 for x, _ in v if x < 0)}")
PY
# The committed figure only for the committed model in the default place; another model's
# or folder's figure goes beside its JSON.
PNG="training/docs/eval_gain_sigma_$SIGMA.png"
[ -n "${MODEL:-}${EVAL_OUT:-}${GUARD_ARGS:-}$SUFFIX" ] && PNG="$OUT/eval_gain_sigma_$SIGMA.png"
if [ -x training/.venv/bin/python ]; then
  training/.venv/bin/python training/plot_eval.py "$OUT" "$PNG"
fi
