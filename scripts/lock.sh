#!/usr/bin/env bash
# Run after changing pyproject.toml's `serve` extra or build-system (`--upgrade` to take new releases): rewrites requirements/serve.lock.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
if ! "$PYTHON" -c 'import platform, sys; sys.exit(sys.version_info[:2] != (3, 11) or sys.platform != "linux" or platform.machine() != "x86_64")'; then
  echo "lock.sh: needs Python 3.11 on linux x86_64, the python:3.11-slim image's platform (set PYTHON)" >&2
  exit 1
fi
tools=$(mktemp -d)
trap 'rm -rf "$tools"' EXIT
"$PYTHON" -m venv "$tools"
"$tools/bin/python" -m pip install -q --disable-pip-version-check "pip==26.3.1" "pip-tools==7.7.0"
# PyPI's files only (the image installs from PyPI): no local wheel folders or indexes from this machine's pip config.
PIP_CONFIG_FILE=/dev/null PIP_FIND_LINKS= "$tools/bin/python" -m piptools compile --quiet --generate-hashes \
  --allow-unsafe --strip-extras --no-emit-index-url --no-emit-find-links \
  --extra serve --build-deps-for wheel -o requirements/serve.lock "$@" pyproject.toml
