#!/usr/bin/env bash
# Create .venv (if missing) and install the project with the given extras (default: everything).
# torch is installed first, pinned to 2.13.0: that is the CPU wheel on this project's machines, while an open
# range would download a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS=${1:-proxy,train,export,serve,dev,tf-import,weights,video,ray}
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
case ",$EXTRAS," in
  *,train,*|*,export,*) .venv/bin/python -m pip install -q "torch==2.13.0" ;;
esac
.venv/bin/python -m pip install -q -e ".[$EXTRAS]"
