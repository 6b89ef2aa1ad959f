# The RayJob's image (rayjob.yaml, `monoresmatch-ray`): the served image with Ray Data added, for
# mrm-predict's Ray engine. Ray is pinned to the RayJob's `rayVersion` (head, workers and the entrypoint must
# run the same Ray and Python), inside what the `ray` extra allows (ray[data]>=2.9). The one other package is
# wget: the KubeRay operator (1.1 and later) probes every Ray pod's readiness and liveness with `wget` inside
# the container, and python:3.11-slim has none. Build the served image first, then, from the repository root:
#   docker build -t monoresmatch-serve:0.1.0 .
#   docker build -f deploy/kubernetes/ray/Dockerfile -t monoresmatch-ray:0.1.0 .
ARG BASE=monoresmatch-serve:0.1.0
FROM ${BASE}
ARG RAY_VERSION=2.49.0
USER root
RUN apt-get update && apt-get install -y --no-install-recommends wget && rm -rf /var/lib/apt/lists/*
RUN python -m pip install "ray[data]==${RAY_VERSION}"
USER 10001:10001
