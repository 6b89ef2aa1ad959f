#!/usr/bin/env bash
# Fresh machine -> a working depth endpoint on http://127.0.0.1:${MRM_PORT:-8000}.
#   bash scripts/quickstart.sh --weights NAME  # the authors' released model NAME (e.g. cs_kitti): download,
#                                              # import, export models/NAME.onnx and serve it
#   bash scripts/quickstart.sh path/ckpt.pt    # exports that checkpoint to models/monoresmatch.onnx and serves it
#   bash scripts/quickstart.sh                 # exports an UNTRAINED (random-init) network and serves it
# `.venv/bin/mrm-weights list` shows the released models (after a --weights run has installed it).
# Trained weights are exported int8 (NNCF on Intel CPUs: its OpenVINO IR .xml + .bin lies beside the .onnx;
# onnxruntime's QDQ, one file, on AMD CPUs, where the OpenVINO EP does not run), the fastest on
# CPU, when the export measures it within 1 % of fp32, else as fp32 (said on stderr); MRM_EXPORT_PRECISION=fp32
# skips int8. The untrained network is exported fp32: its ~0.01 px disparities miss the 1 % bar in int8.
set -euo pipefail
cd "$(dirname "$0")/.."
HOST=${MRM_HOST:-127.0.0.1}
PORT=${MRM_PORT:-8000}
case "${MRM_EXPORT_PRECISION:-int8}" in
  int8) QUANTIZE=(--quantize int8) ;;
  fp32) QUANTIZE=() ;;
  *) echo "quickstart: MRM_EXPORT_PRECISION must be int8 or fp32 (got ${MRM_EXPORT_PRECISION})" >&2; exit 2 ;;
esac
mkdir -p models
if [ "${1:-}" = "--weights" ]; then
  if [ $# -ne 2 ]; then
    echo "quickstart: --weights needs one model name, e.g. --weights cs_kitti (see: mrm-weights list)" >&2
    exit 2
  fi
  bash scripts/setup.sh export,serve,weights
  if ! .venv/bin/mrm-weights fetch "$2" --output-dir models "${QUANTIZE[@]}"; then
    [ ${#QUANTIZE[@]} -gt 0 ] || exit 1
    echo "quickstart: int8 export refused (above): exporting fp32" >&2
    .venv/bin/mrm-weights fetch "$2" --output-dir models
  fi
  exec .venv/bin/mrm-serve --model "models/$2.onnx" --host "$HOST" --port "$PORT"
fi
bash scripts/setup.sh export,serve
if [ $# -ge 1 ]; then
  if ! .venv/bin/mrm-export --checkpoint "$1" --output models/monoresmatch.onnx "${QUANTIZE[@]}"; then
    [ ${#QUANTIZE[@]} -gt 0 ] || exit 1
    echo "quickstart: int8 export refused (above): exporting fp32" >&2
    .venv/bin/mrm-export --checkpoint "$1" --output models/monoresmatch.onnx
  fi
else
  echo "quickstart: no checkpoint given: exporting an UNTRAINED network (random weights): its depth is meaningless" >&2
  echo "quickstart: for real depth use the authors' trained weights: bash scripts/quickstart.sh --weights cs_kitti (all eight: mrm-weights list)" >&2
  .venv/bin/mrm-export --random-init --output models/monoresmatch.onnx
fi
exec .venv/bin/mrm-serve --model models/monoresmatch.onnx --host "$HOST" --port "$PORT"
