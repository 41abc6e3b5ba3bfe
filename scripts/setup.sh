#!/usr/bin/env bash
# Create ./.venv with everything torchrl_sorl needs (CPU torch first, then the package and its extras).
# TORCH_SPEC overrides the torch requirement (e.g. TORCH_SPEC="torch>=2.11" on a CUDA machine).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "${TORCH_SPEC:-torch==2.13.0}"
.venv/bin/python -m pip install -q -e ".[all]"
