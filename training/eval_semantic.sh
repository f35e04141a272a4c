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
# Autzen's labels are ground and unknown only (its LiDAR classes are ground and
# unclassified); Delft, Sevilla and the procedural scene are textured from their classes
# (the segmenter never saw those colours: training recolours them), France and Autzen
# have real colours.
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
mkdir -p "$OUT"
ls -d "$DATA"/flights/test-* > "$OUT/flights.txt"
run_one() {
  local name; name=$(basename "$1")
  local json="$OUT/$name.json"
  [ -f "$json" ] || "$TM" eval --dataset "$1" --methods init,refine --points 1000 \
    --segmenter "$SEGMENTER" --json "$json" > /dev/null 2>&1 || echo "failed: $1" >&2
}
export -f run_one
export OUT TM SEGMENTER
xargs -P 2 -I{} bash -c 'run_one "$1"' _ {} < "$OUT/flights.txt"
python3 - "$OUT" <<'PY'
import json, sys, pathlib, re
out = pathlib.Path(sys.argv[1])
NAMES = ["unknown", "ground", "vegetation", "building", "road"]
METHODS = [("seg_2d", "2D Seg"), ("init_1024", "Geo Init"), ("refine_1024", "Geo Refine")]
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
    for key, _ in METHODS:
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
print("All areas pooled, by flight condition (mIoU: 2D Seg / Geo Init / Geo Refine):")
print()
print("| condition | value | ground | vegetation | building | road | mIoU 2D Seg | mIoU Geo Init | mIoU Geo Refine |")
print("|---|---|---|---|---|---|---|---|---|")
for cond in ("altitude m", "tilt deg", "noise"):
    values = sorted({v for c, v, _ in by_condition if c == cond}, key=lambda v: (len(v), v))
    for value in values:
        rows = {key: iou(by_condition[(cond, value, key)]) for key, _ in METHODS}
        r = rows["refine_1024"]
        cell = lambda n: f"{r[n]:.3f}" if n in r else "-"
        print(f"| {cond} | {value} | {cell('ground')} | {cell('vegetation')} | {cell('building')} | {cell('road')} | "
              + " | ".join(f"{rows[k]['miou']:.3f}" for k, _ in METHODS) + " |")
print("(per-class columns: Geo Refine)")
print()
for key, label in METHODS:
    vals = [(l[key], name) for l, name in lanes if l.get(key) is not None]
    if vals:
        worst = min(vals)
        mean = sum(x for x, _ in vals) / len(vals)
        print(f"{label}: lane mIoU mean {mean:.3f}, worst {worst[0]:.3f} ({worst[1]}), {len(vals)} lanes")
PY
