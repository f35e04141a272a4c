#!/usr/bin/env bash
# Makes the virtual environment of tests/exports/check_exports.py (GDAL through rasterio,
# rio-cogeo, pyproj/PROJ, trimesh; pinned wheels from PyPI):
#   tests/exports/setup.sh VENV        (idempotent: an existing venv is reused)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="$1"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
echo "$venv"
