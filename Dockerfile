# The monoResMatch depth service: FastAPI + onnxruntime on CPU (CPU and OpenVINO execution providers), no torch.
#
#   mrm-export --checkpoint ckpt.pt --output models/monoresmatch.onnx   # see models/README.md
#   docker build -t monoresmatch-serve .
#   docker run --rm -p 8000:8000 monoresmatch-serve                     # or: -v "$PWD/models:/models:ro"
#
# Settings are MRM_* environment variables (MRM_PORT, MRM_THREADS, MRM_PROVIDER, MRM_MAX_UPLOAD_BYTES, ...).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# The `serve` extra only (fastapi, uvicorn, onnxruntime-openvino, ... and the base numpy/Pillow/tqdm), from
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

# The model: whatever models/ holds at build time (export it there first), or a volume mounted on /models.
COPY models/ /models/

USER 10001:10001
WORKDIR /srv
ENV MRM_HOST=0.0.0.0 \
    MRM_PORT=8000 \
    MRM_MODEL_PATH=/models/monoresmatch.onnx
EXPOSE 8000
# Ready = model loaded and warmed up. python:3.11-slim has no curl: the probe is urllib, on MRM_PORT.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 CMD ["python", "-m", "service.healthcheck"]
# SIGTERM (docker stop) lets in-flight requests finish, up to MRM_SHUTDOWN_TIMEOUT_S (30 s; docker stop's
# own default grace is 10 s: use `docker stop -t 35` to give them all of it).
CMD ["mrm-serve"]
