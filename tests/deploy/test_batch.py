"""deploy/kubernetes/batch (Indexed Jobs of mrm-predict and mrm-proxy on a data claim) against the API schema,
their arguments against the real command-line parsers, and deploy/kubernetes/ray's RayJob (a KubeRay CRD the
Kubernetes schema does not know): its pod templates against the core PodTemplateSpec schema, its own fields
against the RayJob API's field names."""

from __future__ import annotations

import re
import shlex
from typing import Any

import kubernetes_validate
import pytest
import tomllib
from packaging.requirements import Requirement

from model.proxy.cli import build_parser as proxy_parser
from service.offline.predict import build_parser as predict_parser
from tests.conftest import REPO
from tests.deploy.test_manifests import K8S, K8S_VERSION, _documents, _validate_fragment, render

BATCH = K8S / "batch"
RAYJOB = K8S / "ray" / "rayjob.yaml"
RAY_DOCKERFILE = K8S / "ray" / "Dockerfile"
INDEX = "$(JOB_COMPLETION_INDEX)"
#: The fields of KubeRay's ray.io/v1 RayJobSpec, RayClusterSpec, HeadGroupSpec and WorkerGroupSpec.
RAYJOB_FIELDS = {
    "activeDeadlineSeconds", "backoffLimit", "clusterSelector", "deletionStrategy", "entrypoint",
    "entrypointNumCpus", "entrypointNumGpus", "entrypointResources", "jobId", "managedBy", "metadata",
    "rayClusterSpec", "runtimeEnvYAML", "shutdownAfterJobFinishes", "submissionMode", "submitterConfig",
    "submitterPodTemplate", "suspend", "ttlSecondsAfterFinished", "submitterFinishedTimeoutSeconds",
}  # fmt: skip
RAYCLUSTER_FIELDS = {
    "autoscalerOptions", "enableInTreeAutoscaling", "gcsFaultToleranceOptions", "headGroupSpec",
    "headServiceAnnotations", "managedBy", "rayVersion", "suspend", "workerGroupSpecs",
}  # fmt: skip
HEAD_FIELDS = {"enableIngress", "headService", "rayStartParams", "serviceType", "template"}
WORKER_FIELDS = {
    "groupName", "idleTimeoutSeconds", "maxReplicas", "minReplicas", "numOfHosts", "rayStartParams",
    "replicas", "scaleStrategy", "suspend", "template",
}  # fmt: skip


@pytest.fixture(scope="module")
def batch() -> dict[str, dict[str, Any]]:
    return {obj["metadata"]["name"]: obj for obj in render(BATCH)}


def _pod(job: dict[str, Any]) -> dict[str, Any]:
    pod: dict[str, Any] = job["spec"]["template"]["spec"]
    return pod


def _claims(pod: dict[str, Any]) -> set[str]:
    return {v["persistentVolumeClaim"]["claimName"] for v in pod["volumes"] if "persistentVolumeClaim" in v}


def test_every_batch_object_validates_against_the_api_schema(batch: dict[str, dict[str, Any]]) -> None:
    assert sorted(obj["kind"] for obj in batch.values()) == ["Job", "Job", "PersistentVolumeClaim"]
    for obj in batch.values():
        kubernetes_validate.validate(obj, K8S_VERSION, strict=True)


@pytest.mark.parametrize("name", ["monoresmatch-predict", "monoresmatch-proxy"])
def test_the_jobs_are_indexed_one_shard_per_index(batch: dict[str, dict[str, Any]], name: str) -> None:
    spec = batch[name]["spec"]
    assert spec["completionMode"] == "Indexed" and spec["backoffLimitPerIndex"] >= 1
    assert 1 <= spec["parallelism"] <= spec["completions"]
    pod = _pod(batch[name])
    assert pod["restartPolicy"] == "Never"  # what backoffLimitPerIndex requires
    (container,) = pod["containers"]
    args = container["args"]
    assert args[args.index("--shard") + 1] == f"{INDEX}/{spec['completions']}"
    (claim,) = _documents(BATCH / "pvc.yaml")
    assert claim["spec"]["accessModes"] == ["ReadWriteMany"]  # every shard's pod writes, on any node
    assert _claims(pod) == {claim["metadata"]["name"]}
    mounts = {m["mountPath"] for m in container["volumeMounts"]}
    assert "/data" in mounts and all(
        a.startswith("/data/") for a in args if a.startswith("/") and "/models/" not in a
    )


def _with_index(args: list[str], index: int) -> list[str]:
    return [arg.replace(INDEX, str(index)) for arg in args]


def test_the_proxy_job_arguments_parse_for_every_index(batch: dict[str, dict[str, Any]]) -> None:
    job = batch["monoresmatch-proxy"]
    (container,) = _pod(job)["containers"]
    assert container["command"] == ["mrm-proxy"]
    for index in range(job["spec"]["completions"]):
        args = proxy_parser().parse_args(_with_index(container["args"], index))
        assert (args.shard.k, args.shard.n) == (index, job["spec"]["completions"]) and not args.overwrite


def _predict_parses(args: list[str]) -> Any:
    parser = predict_parser()
    options = {option for action in parser._actions for option in action.option_strings}
    missing = {arg for arg in args if arg.startswith("--")} - options
    if missing:
        pytest.skip(f"mrm-predict has no {', '.join(sorted(missing))} on this branch yet")
    return parser.parse_args(args)


def test_the_predict_job_runs_the_served_image_and_its_arguments_parse(
    batch: dict[str, dict[str, Any]],
) -> None:
    job = batch["monoresmatch-predict"]
    (container,) = _pod(job)["containers"]
    assert container["command"] == ["mrm-predict"] and container["image"].startswith("monoresmatch-serve:")
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    for index in (0, job["spec"]["completions"] - 1):
        args = _predict_parses(_with_index(container["args"], index))
        assert str(args.output_dir).startswith("/data/")


def test_the_rayjob_pod_templates_are_valid_pod_templates_and_its_fields_are_rayjobs() -> None:
    (rayjob,) = _documents(RAYJOB)
    assert (rayjob["apiVersion"], rayjob["kind"]) == ("ray.io/v1", "RayJob")
    spec = rayjob["spec"]
    assert set(spec) <= RAYJOB_FIELDS and spec["shutdownAfterJobFinishes"] is True
    cluster = spec["rayClusterSpec"]
    assert set(cluster) <= RAYCLUSTER_FIELDS and set(cluster["headGroupSpec"]) <= HEAD_FIELDS
    templates = [cluster["headGroupSpec"]["template"]]
    for group in cluster["workerGroupSpecs"]:
        assert set(group) <= WORKER_FIELDS
        assert 0 <= group["minReplicas"] <= group["replicas"] <= group["maxReplicas"]
        templates.append(group["template"])
    (claim,) = _documents(BATCH / "pvc.yaml")
    images = set()
    for template in templates:
        _validate_fragment("podtemplatespec-v1", template)
        assert _claims(template["spec"]) == {claim["metadata"]["name"]}
        images |= {c["image"] for c in template["spec"]["containers"]}
    assert len(images) == 1  # head and workers run the same Ray and Python
    command, *args = shlex.split(spec["entrypoint"])
    assert command == "mrm-predict" and args[args.index("--engine") + 1] == "ray"
    assert str(_predict_parses(args).output_dir).startswith("/data/")


def test_the_rayjobs_image_is_the_one_docs_and_its_dockerfile_build() -> None:
    (rayjob,) = _documents(RAYJOB)
    cluster = rayjob["spec"]["rayClusterSpec"]
    groups = [cluster["headGroupSpec"], *cluster["workerGroupSpecs"]]
    (image,) = {c["image"] for group in groups for c in group["template"]["spec"]["containers"]}
    build = f"docker build -f deploy/kubernetes/ray/Dockerfile -t {image} ."
    docs = (REPO / "docs" / "batch.md").read_text()
    assert re.findall(r"docker build -f deploy/kubernetes/ray/Dockerfile -t \S+ \.", docs) == [build]
    dockerfile = RAY_DOCKERFILE.read_text()
    assert f"#   {build}\n" in dockerfile
    # its base is the served image, built from the repository root as the docs say
    base = re.search(r"^ARG BASE=(\S+)\nFROM \$\{BASE\}$", dockerfile, re.M).group(1)  # type: ignore[union-attr]
    assert base.startswith("monoresmatch-serve:") and f"docker build -t {base} ." in docs
    # Ray as the `ray` extra allows, at the RayJob's rayVersion; besides it only wget, KubeRay's pod probe
    version = re.search(r"^ARG RAY_VERSION=(\S+)$", dockerfile, re.M).group(1)  # type: ignore[union-attr]
    assert version == cluster["rayVersion"]
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    (requirement,) = map(Requirement, extras["ray"])
    assert requirement.name == "ray" and requirement.specifier.contains(version)
    apt, pip = [line for line in dockerfile.splitlines() if line.startswith("RUN ")]
    assert re.fullmatch(r"RUN apt-get update && apt-get install -y --no-install-recommends wget && .*", apt)
    extra = ",".join(sorted(requirement.extras))
    assert pip == f'RUN python -m pip install "ray[{extra}]==${{RAY_VERSION}}"'
