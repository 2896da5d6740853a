#!/usr/bin/env bash
# Create .venv (if missing) and install netpg-torchrl with its extras.
#
# torch: on a machine without an NVIDIA GPU we first ask pip for the CPU wheel
# torch==2.13.0 (it is on local disk on our CI/dev machines, and a CPU build on
# PyPI otherwise), so the later `pip install -e .` finds torch already satisfied
# and never pulls a multi-GB CUDA build. With an NVIDIA GPU (nvidia-smi works)
# or NETPG_TORCH=default, we skip that step and pip resolves torch normally.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${VENV:-.venv}
# sweep: ray, so that CI runs the Ray tests (tests/test_sweeps.py skips them without it).
EXTRAS=${EXTRAS:-dev,envs,sweep}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  if [ "${NETPG_TORCH:-auto}" = "cpu" ] || { [ "${NETPG_TORCH:-auto}" = "auto" ] && ! nvidia-smi >/dev/null 2>&1; }; then
    echo "[setup] no NVIDIA GPU found: installing the CPU wheel torch==2.13.0 first"
    $PIP install -q "torch==2.13.0"
  fi
fi
$PIP install -q -e ".[$EXTRAS]"
echo "[setup] done: $($VENV/bin/python -c 'import torch, torchrl; print("torch", torch.__version__, "torchrl", torchrl.__version__)')"
