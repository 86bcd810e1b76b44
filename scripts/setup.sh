#!/usr/bin/env bash
# Create (or reuse) .venv with ippo-ctrl and every extra (the full development install: what the demo, the
# tests, the benchmarks and training need). Safe to run again: it only installs what is missing.
#   PYTHON=python3.11 bash scripts/setup.sh     # choose the interpreter (>= 3.10)
#   EXTRAS=dev,sim bash scripts/setup.sh        # fewer extras (pyproject.toml lists them)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
EXTRAS=${EXTRAS:-dev,all}

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV with $($PYTHON --version)"
  "$PYTHON" -m venv "$VENV"
fi
PY="$VENV/bin/python"
stamp="$VENV/.ippo-ctrl-installed"
# Reinstall when pyproject.toml changed since the last install.
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ]; then
  exit 0
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
# torch first, pinned: on this project's machines 2.13.0 is a local CPU build. An open range with no torch
# installed would pull a multi-GB CUDA build; pyproject.toml keeps the range open for users elsewhere.
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing torch==2.13.0"
  "$PY" -m pip install -q "torch==2.13.0"
fi
echo "setup: installing ippo-ctrl[$EXTRAS] (editable)"
"$PY" -m pip install -q -e ".[$EXTRAS]"
touch "$stamp"
