#!/usr/bin/env bash
# Creates training/.venv with the trainer's packages (PyPI only).
set -euo pipefail
cd "$(dirname "$0")"
python3 -m venv .venv
.venv/bin/pip install --upgrade pip setuptools
.venv/bin/pip install -r requirements.txt
.venv/bin/python -c "import torch, onnx, onnxruntime; print('torch', torch.__version__, '| onnx', onnx.__version__, '| onnxruntime', onnxruntime.__version__)"
