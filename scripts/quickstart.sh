#!/usr/bin/env bash
# Fresh machine -> a working depth endpoint on http://127.0.0.1:${MRM_PORT:-8000}.
#   bash scripts/quickstart.sh                 # exports an UNTRAINED (random-init) network and serves it
#   bash scripts/quickstart.sh path/ckpt.pt    # exports that checkpoint and serves it
# The model goes to models/monoresmatch.onnx (the path the Docker image serves).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh export,serve
mkdir -p models
if [ $# -ge 1 ]; then
  .venv/bin/mrm-export --checkpoint "$1" --output models/monoresmatch.onnx
else
  echo "quickstart: no checkpoint given: exporting an UNTRAINED network (random weights): its depth is meaningless" >&2
  .venv/bin/mrm-export --random-init --output models/monoresmatch.onnx
fi
exec .venv/bin/mrm-serve --model models/monoresmatch.onnx --host "${MRM_HOST:-127.0.0.1}" --port "${MRM_PORT:-8000}"
