# The monoResMatch depth service: FastAPI + onnxruntime on CPU (CPU and OpenVINO execution providers), no torch.
#
#   mrm-export --checkpoint ckpt.pt --output models/monoresmatch.onnx   # see models/README.md
#   docker build -t monoresmatch-serve .                                # serves what models/ holds
#   docker build --build-arg WEIGHTS=cs_kitti -t monoresmatch-serve .   # or: the authors' released model
#   docker run --rm -p 8000:8000 monoresmatch-serve                     # or: -v "$PWD/models:/models:ro"
#
# Settings are MRM_* environment variables (MRM_PORT, MRM_THREADS, MRM_PROVIDER, MRM_MAX_UPLOAD_BYTES, ...).

# ---- Stage 1, optional: one of the authors' released models -> /out/NAME.onnx (`mrm-weights fetch`), int8 with
# its OpenVINO IR NAME.xml + NAME.bin beside it unless QUANTIZE is empty.
#   --build-arg WEIGHTS=NAME                    download NAME from Google Drive (names: `mrm-weights list`)
#   --build-arg QUANTIZE=                       export the fp32 graph instead of int8
#   --build-arg WEIGHTS_SOURCE=path/in/context  with WEIGHTS=NAME: that zip / tar / folder of the build context
#                                               instead (not under a folder .dockerignore leaves out)
#   --build-arg WEIGHTS_NET_SIZE=HxW            network input size (default 384x1280)
# Without WEIGHTS this stage installs nothing and /out stays empty; torch and TensorFlow never reach the image.
FROM python:3.11-slim AS weights
ARG WEIGHTS=""
ARG WEIGHTS_SOURCE=""
ARG WEIGHTS_NET_SIZE=384x1280
ARG QUANTIZE=int8
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    TF_CPP_MIN_LOG_LEVEL=2
COPY pyproject.toml README.md /src/
COPY model/ /src/model/
COPY export/ /src/export/
COPY service/ /src/service/
# The export verifies the ONNX on the KITTI frame that export/ ships as package data.
# The archive, if any (pyproject.toml stands in when there is none: COPY needs a source).
COPY ${WEIGHTS_SOURCE:-pyproject.toml} /tmp/weights-source
RUN set -eu; mkdir -p /out; \
    if [ -z "$WEIGHTS" ]; then \
      if [ -n "$WEIGHTS_SOURCE" ]; then echo "weights: WEIGHTS_SOURCE needs WEIGHTS=NAME too (see mrm-weights list)" >&2; exit 1; fi; \
      exit 0; \
    fi; \
    python -m pip install "torch==2.13.0"; \
    python -m pip install -e "/src[weights]"; \
    if [ -n "$WEIGHTS_SOURCE" ]; then set -- --source /tmp/weights-source; else set --; fi; \
    if [ -n "$QUANTIZE" ]; then set -- "$@" --quantize "$QUANTIZE"; fi; \
    mrm-weights fetch "$WEIGHTS" --output-dir /tmp/models --net-size "$WEIGHTS_NET_SIZE" "$@"; \
    for suffix in onnx xml bin; do \
      if [ -f "/tmp/models/$WEIGHTS.$suffix" ]; then mv "/tmp/models/$WEIGHTS.$suffix" /out/; fi; \
    done

# ---- Stage 2: the service.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# The `serve` extra only (fastapi, uvicorn, onnxruntime with the OpenVINO plugin EP, ... and the base
# numpy/Pillow/tqdm), from
# requirements/serve.lock with every hash checked (scripts/lock.sh refreshes it): the same build gives the same
# packages. This layer is reused while only the code changes.
COPY requirements/serve.lock /tmp/src/requirements/serve.lock
RUN python -m pip install --require-hashes --no-deps -r /tmp/src/requirements/serve.lock

# The project itself, with no dependency resolution and the locked setuptools (no build isolation): only the
# service package (it imports nothing from model/ or export/). No torch.
COPY pyproject.toml README.md /tmp/src/
COPY service/ /tmp/src/service/
RUN python -m pip install --no-deps --no-build-isolation /tmp/src \
    && rm -rf /tmp/src \
    && useradd --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin mrm

# The model: whatever models/ holds at build time (export it there first; an int8 model's .xml and .bin with
# it), or a volume mounted on /models; with WEIGHTS=NAME, /models/NAME.onnx from stage 1.
COPY models/ /models/
COPY --from=weights /out/ /models/
ARG WEIGHTS=""

USER 10001:10001
WORKDIR /srv
ENV MRM_HOST=0.0.0.0 \
    MRM_PORT=8000 \
    MRM_GRPC_PORT=8081 \
    MRM_MODEL_PATH=/models/${WEIGHTS:-monoresmatch}.onnx
EXPOSE 8000 8081
# Ready = model loaded and warmed up. python:3.11-slim has no curl: the probe is urllib, on MRM_PORT.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 CMD ["python", "-m", "service.healthcheck"]
# SIGTERM (docker stop) lets in-flight requests finish, up to MRM_SHUTDOWN_TIMEOUT_S (30 s; docker stop's
# own default grace is 10 s: use `docker stop -t 35` to give them all of it).
CMD ["mrm-serve"]
