#!/usr/bin/env bash
# Set up everything (idempotent), lint, type-check and run the whole test suite (slow tests included), then the
# service tests again in .venv-serve, which has only the `serve` and `dev` extras (the Docker image's
# environment: no torch).
# Extra arguments go to the main pytest run, e.g. `bash scripts/test.sh -m "not slow"` for the quick subset.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The page tests (tests/service/http/test_page.py) drive Debian's chromium; install it rather than let them skip.
if [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" -eq 0 ]; then sudo=(); elif command -v sudo >/dev/null; then sudo=(sudo -n); else
    echo "test.sh: /usr/bin/chromium is missing and this is not root: apt-get install chromium" >&2; exit 1
  fi
  # A fresh machine's unattended upgrades, or a second run, may hold dpkg's lock: wait for it, up to 10 minutes.
  apt=("${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=600)
  "${apt[@]}" update -q
  "${apt[@]}" install -y -q chromium
fi
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/lint-imports  # the layer contracts of pyproject.toml's [tool.importlinter]
.venv/bin/python -m pytest "$@"

PY=${PYTHON:-python3}
if [ ! -x .venv-serve/bin/python ]; then
  "$PY" -m venv .venv-serve
fi
stamp=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat .venv-serve/pyproject.sha256 2>/dev/null)" != "$stamp" ]; then  # reinstall when the extras change
  .venv-serve/bin/python -m pip install -q --upgrade pip
  .venv-serve/bin/python -m pip install -q -e ".[serve,dev]"
  echo "$stamp" >.venv-serve/pyproject.sha256
fi
.venv-serve/bin/python -c 'import importlib.util, sys; sys.exit("torch is in .venv-serve" if importlib.util.find_spec("torch") else 0)'
.venv-serve/bin/python -m pytest tests/service -m "not slow"
