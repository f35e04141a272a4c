#!/usr/bin/env bash
# The refinement's two backends side by side on this machine, one thread each:
# `terrainmesh bench --json` of the default (tract) build and of the `onnxruntime` build,
# run back to back, then their frame_ms / network_ms and the tract / ONNX Runtime ratios.
#
#   bash services/refine/bench-backends.sh [REPEATS]
#   ROUNDS=5 bash services/refine/bench-backends.sh                   # more rounds (default 3)
#   MODEL=path/to/other.onnx bash services/refine/bench-backends.sh   # another model file
#
# The onnxruntime build goes to target/ort (it cannot share target/release: the two
# features are exclusive). The ONNX Runtime library comes from ORT_DYLIB_PATH, else from
# the `onnxruntime` wheel in training/.venv (`bash training/setup.sh` installs it); without
# one the script says so and stops. Writes every round's two JSON files to $OUT (default
# target/bench-backends) and prints the medians over the rounds with their range.
set -euo pipefail
cd "$(dirname "$0")/../.."
REPEATS=${1:-30}
ROUNDS=${ROUNDS:-3}
OUT=${OUT:-target/bench-backends}
mkdir -p "$OUT"
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  ORT_DYLIB_PATH=$(ls training/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n1 || true)
fi
if [ -z "$ORT_DYLIB_PATH" ] || [ ! -f "$ORT_DYLIB_PATH" ]; then
  echo "no ONNX Runtime library: set ORT_DYLIB_PATH or run bash training/setup.sh" >&2
  exit 2
fi
export ORT_DYLIB_PATH
cargo build --release --bin terrainmesh
cargo build --release --no-default-features --features onnxruntime --target-dir target/ort --bin terrainmesh
MODEL_ARGS=()
[ -n "${MODEL:-}" ] && MODEL_ARGS=(--model "$MODEL")
# Rounds alternate the two builds, so both see the same moments of a shared machine; the
# ratio is taken within each round.
for round in $(seq 1 "$ROUNDS"); do
  target/release/terrainmesh bench --json --repeats "$REPEATS" "${MODEL_ARGS[@]}" > "$OUT/tract-$round.json"
  target/ort/release/terrainmesh bench --json --repeats "$REPEATS" "${MODEL_ARGS[@]}" > "$OUT/onnxruntime-$round.json"
done
python3 - "$OUT" "$ORT_DYLIB_PATH" "$ROUNDS" <<'PY'
import json, pathlib, statistics, sys
out, rounds = pathlib.Path(sys.argv[1]), int(sys.argv[3])
t = [json.loads((out / f"tract-{r}.json").read_text()) for r in range(1, rounds + 1)]
o = [json.loads((out / f"onnxruntime-{r}.json").read_text()) for r in range(1, rounds + 1)]
print(f"model {t[0]['model']}, one thread, median of {t[0]['repeats']} runs per round, {rounds} alternating rounds "
      f"(ONNX Runtime: {pathlib.Path(sys.argv[2]).name}); cells: median of the rounds [lowest, highest]")
cell = lambda xs: f"{statistics.median(xs):.1f} [{min(xs):.1f}, {max(xs):.1f}]"
print("| | tract | ONNX Runtime | tract / ORT (same round) |")
print("|---|---|---|---|")
for name, tk, ok in (("frame_ms (whole worker pipeline)", "frame_ms", "frame_ms_onnxruntime"),
                     ("network_ms (one network run)", "network_ms", "network_ms_onnxruntime")):
    tv, ov = [x[tk] for x in t], [x[ok] for x in o]
    ratios = [a / b for a, b in zip(tv, ov)]
    print(f"| {name} | {cell(tv)} | {cell(ov)} | {statistics.median(ratios):.2f}x [{min(ratios):.2f}, {max(ratios):.2f}] |")
for key in ("refine_input_ms", "guard_ms"):
    print(f"| {key} | {cell([x[key] for x in t])} | {cell([x[key] for x in o])} | |")
for i, stage in enumerate(t[0]["frame_stages_ms"]):
    tv = [x["frame_stages_ms"][i]["ms"] for x in t]
    ov = [x["frame_stages_ms"][i]["ms"] for x in o]
    print(f"| stage {stage['stage']} | {cell(tv)} | {cell(ov)} | |")
PY
