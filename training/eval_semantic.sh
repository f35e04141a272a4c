#!/usr/bin/env bash
# The held-out semantic evaluation (issue 11's tables): every test lane make_data.sh
# rendered (procedural scene 3 and the test strips of Autzen, France, Delft and Sevilla;
# 35/70/100/150 m; nadir and 15 degrees; noise none, SLAM, SfM-like; 1000 points) through
# the workers' pipeline with the segmenter: per-class IoU of the 2D segmentation itself
# (`seg_2d`), of the segmentation sampled onto the init mesh (Geo Init, `init_1024`) and
# onto the shipped refined mesh (Geo Refine, `refine_1024`), against the rendered label
# images. IoU pools pixel counts over frames and lanes.
#
#   bash training/eval_semantic.sh                       # the committed segmenter
#   SEGMENTER=path.onnx EVAL_OUT=dir bash training/eval_semantic.sh   # another one
#
# Autzen's labels are its LiDAR's ground plus classes derived for its unclassified
# returns (make_data.sh, `--classes fill`); Delft, Sevilla and the procedural scene are
# textured from their classes (the segmenter never saw those colours: training recolours
# them), France and Autzen have real colours.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${TRAINING_DATA:-training/data}
SEGMENTER=${SEGMENTER:-default}
OUT=${EVAL_OUT:-training/runs/eval-semantic}
TM=target/release/terrainmesh
if [ "$SEGMENTER" != default ] && [ -z "${EVAL_OUT:-}" ]; then
  echo "SEGMENTER needs its own EVAL_OUT" >&2
  exit 2
fi
# sem_refine needs a model with the stage (contract terrainmesh-segment/2): for a 2D
# segmenter alone, EVAL_METHODS=init,refine.
METHODS_ARG=${EVAL_METHODS:-init,refine,sem_refine}
mkdir -p "$OUT"
ls -d "$DATA"/flights/test-* > "$OUT/flights.txt"
run_one() {
  local name; name=$(basename "$1")
  local json="$OUT/$name.json"
  [ -f "$json" ] || "$TM" eval --dataset "$1" --methods "$METHODS_ARG" --points 1000 \
    --segmenter "$SEGMENTER" --json "$json" > /dev/null 2>&1 || echo "failed: $1" >&2
}
export -f run_one
export OUT TM SEGMENTER METHODS_ARG
xargs -P 2 -I{} bash -c 'run_one "$1"' _ {} < "$OUT/flights.txt"
python3 - "$OUT" <<'PY'
import json, sys, pathlib, re
out = pathlib.Path(sys.argv[1])
NAMES = ["unknown", "ground", "vegetation", "building", "road"]
METHODS = [("seg_2d", "2D Seg"), ("init_1024", "Geo Init"), ("refine_1024", "Geo Refine"), ("sem_refine_1024", "Sem Refine")]
geometry = []  # (area, lane, {method: (l1_m, chamfer_m2)})
pooled = {}   # (area, method) -> [inter, union, truth] per class
lanes = []    # (miou per method, lane)
by_condition = {}  # (condition, value, method) -> [inter, union, truth] per class
for p in sorted(out.glob("test-*.json")):
    m = re.match(r"test-(.+)-a(\d+)-p(\d+)-(none|slam|sfm)\.json", p.name)
    if not m:
        continue
    r = json.loads(p.read_text())
    area = m.group(1)
    lane_miou = {}
    geometry.append((area, p.stem[5:], {k: (r[k]["l1_m"], r[k]["chamfer_m2"]) for k in ("refine_1024", "sem_refine_1024") if k in r}))
    for key, _ in METHODS:
        if key not in r:
            continue
        px = r[key]["iou_pixels"]
        acc = pooled.setdefault((area, key), [[0] * 5, [0] * 5, [0] * 5])
        for k, name in enumerate(("intersection", "union", "truth")):
            for c in range(5):
                acc[k][c] += px[name][c]
        lane_miou[key] = r[key]["iou"].get("miou")
        for cond, value in (("altitude m", m.group(2)), ("tilt deg", m.group(3)), ("noise", m.group(4))):
            acc2 = by_condition.setdefault((cond, value, key), [[0] * 5, [0] * 5, [0] * 5])
            for k, name in enumerate(("intersection", "union", "truth")):
                for c in range(5):
                    acc2[k][c] += px[name][c]
    lanes.append((lane_miou, p.stem[5:]))
def iou(acc):
    inter, union, truth = acc
    v = {NAMES[c]: inter[c] / union[c] for c in range(1, 5) if truth[c] > 0}
    if v:
        v["miou"] = sum(v.values()) / len(v)
    return v
areas = sorted({a for a, _ in pooled})
print("| area | method | ground | vegetation | building | road | mIoU |")
print("|---|---|---|---|---|---|---|")
METHODS = [(k, l) for k, l in METHODS if any((a, k) in pooled for a in areas)]
for area in areas + ["all"]:
    for key, label in METHODS:
        if area == "all":
            acc = [[sum(pooled[(a, key)][k][c] for a in areas) for c in range(5)] for k in range(3)]
        else:
            acc = pooled[(area, key)]
        v = iou(acc)
        cell = lambda n: f"{v[n]:.3f}" if n in v else "-"
        print(f"| {area} | {label} | {cell('ground')} | {cell('vegetation')} | {cell('building')} | {cell('road')} | {cell('miou')} |")
print()
LAST = METHODS[-1]
print(f"All areas pooled, by flight condition (per-class columns: {LAST[1]}; mIoU of each method):")
print()
print("| condition | value | ground | vegetation | building | road | " + " | ".join(f"mIoU {l}" for _, l in METHODS) + " |")
print("|---|---|---|---|---|---|" + "---|" * len(METHODS))
for cond in ("altitude m", "tilt deg", "noise"):
    values = sorted({v for c, v, _ in by_condition if c == cond}, key=lambda v: (len(v), v))
    for value in values:
        rows = {key: iou(by_condition[(cond, value, key)]) for key, _ in METHODS}
        r = rows[LAST[0]]
        cell = lambda n: f"{r[n]:.3f}" if n in r else "-"
        print(f"| {cond} | {value} | {cell('ground')} | {cell('vegetation')} | {cell('building')} | {cell('road')} | "
              + " | ".join(f"{rows[k]['miou']:.3f}" for k, _ in METHODS) + " |")
print()
for key, label in METHODS:
    vals = [(l[key], name) for l, name in lanes if l.get(key) is not None]
    if vals:
        worst = min(vals)
        mean = sum(x for x, _ in vals) / len(vals)
        print(f"{label}: lane mIoU mean {mean:.3f}, worst {worst[0]:.3f} ({worst[1]}), {len(vals)} lanes")
both = [(a, lane, g) for a, lane, g in geometry if len(g) == 2]
if both:
    print()
    print("Geometry, Sem Refine vs Geo Refine (lane means of the frame means; l2 = depth L1 m, l3 = Chamfer m^2):")
    print()
    print("| area | lanes | l2 Geo Refine | l2 Sem Refine | l3 Geo Refine | l3 Sem Refine |")
    print("|---|---|---|---|---|---|")
    for area in sorted({a for a, _, _ in both}) + ["all"]:
        rows = [g for a, _, g in both if area in ("all", a)]
        mean = lambda k, i: sum(g[k][i] for g in rows) / len(rows)
        print(f"| {area} | {len(rows)} | {mean('refine_1024', 0):.3f} | {mean('sem_refine_1024', 0):.3f} | "
              f"{mean('refine_1024', 1):.3f} | {mean('sem_refine_1024', 1):.3f} |")
    rel = [(g["sem_refine_1024"][0] / g["refine_1024"][0] - 1, lane) for _, lane, g in both]
    rel3 = [(g["sem_refine_1024"][1] / g["refine_1024"][1] - 1, lane) for _, lane, g in both]
    for name, r in (("l2", rel), ("l3", rel3)):
        worst = max(r)
        print(f"{name} Sem Refine / Geo Refine - 1 per lane: mean {sum(x for x, _ in r) / len(r):+.2%}, "
              f"worst {worst[0]:+.2%} ({worst[1]}), best {min(r)[0]:+.2%}, better on {sum(x < 0 for x, _ in r)} of {len(r)}")
PY
