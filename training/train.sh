#!/usr/bin/env bash
# The one training command: renders and exports the data (skipped where present), trains
# the refinement network from scratch on the CPU (resumes from training/runs/default/last.pt
# when run again), and exports the ONNX model, the numerics fixture's PyTorch outputs, the
# manifest and the curves. Extra arguments go to train.py (e.g. --epochs, --run).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=training/.venv/bin/python
[ -x "$PY" ] || { echo "run training/setup.sh first" >&2; exit 1; }
bash training/make_data.sh
bash services/refine/tests/fixtures/make_fixture.sh
$PY training/train.py "$@"
$PY training/export.py --run training/runs/default --command "bash training/train.sh $*"
