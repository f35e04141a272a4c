#!/usr/bin/env bash
# The refinement's two backends side by side on this machine, one thread each:
# `terrainmesh bench --json` of the default (tract) build and of the `onnxruntime` build,
# run back to back, then their frame_ms / network_ms and the tract / ONNX Runtime ratios.
#
#   bash services/refine/bench-backends.sh [REPEATS]
#   MODEL=path/to/other.onnx bash services/refine/bench-backends.sh   # another model file
#
# The onnxruntime build goes to target/ort (it cannot share target/release: the two
# features are exclusive). The ONNX Runtime library comes from ORT_DYLIB_PATH, else from
# the `onnxruntime` wheel in training/.venv (`bash training/setup.sh` installs it); without
# one the script says so and stops. Writes both JSON files to $OUT (default
# target/bench-backends).
set -euo pipefail
cd "$(dirname "$0")/../.."
REPEATS=${1:-30}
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
target/release/terrainmesh bench --json --repeats "$REPEATS" "${MODEL_ARGS[@]}" > "$OUT/tract.json"
target/ort/release/terrainmesh bench --json --repeats "$REPEATS" "${MODEL_ARGS[@]}" > "$OUT/onnxruntime.json"
python3 - "$OUT" "$ORT_DYLIB_PATH" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
t = json.loads((out / "tract.json").read_text())
o = json.loads((out / "onnxruntime.json").read_text())
print(f"model {t['model']}, one thread, median of {t['repeats']} (ONNX Runtime: {pathlib.Path(sys.argv[2]).name})")
print("| | tract | ONNX Runtime | tract / ORT |")
print("|---|---|---|---|")
for name, tk, ok in (("frame_ms (whole worker pipeline)", "frame_ms", "frame_ms_onnxruntime"),
                     ("network_ms (one network run)", "network_ms", "network_ms_onnxruntime")):
    print(f"| {name} | {t[tk]:.1f} | {o[ok]:.1f} | {t[tk] / o[ok]:.2f}x |")
print(f"| refine_input_ms (both) | {t['refine_input_ms']:.1f} | {o['refine_input_ms']:.1f} | |")
PY
