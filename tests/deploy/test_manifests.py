"""deploy/: Kubernetes objects against the API schemas (offline), KServe objects field by field, and every
port, probe path and MRM_* variable against `service.settings.Settings` and the app's own routes."""

from __future__ import annotations

import copy
import re
from pathlib import Path, PurePosixPath
from typing import Any

import jsonschema
import kubernetes_validate
import pytest
import yaml
from kubernetes_validate import utils as kv_utils
from referencing import Registry, Resource

from service.http.app import create_app
from service.settings import Settings
from tests.conftest import REPO

DEPLOY = REPO / "deploy"
K8S = DEPLOY / "kubernetes"
K8S_VERSION = "1.33.0"
ENV_NAMES = {f"MRM_{name.upper()}" for name in Settings.model_fields}
ROUTES = frozenset(create_app(Settings()).openapi()["paths"])


def _documents(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def _apply_json_patch(document: dict[str, Any], operations: list[dict[str, Any]]) -> None:
    """RFC 6902 `add` (what the overlays use), with `-` for the end of a list."""
    for operation in operations:
        assert operation["op"] == "add", operation
        *parents, last = operation["path"].strip("/").split("/")
        node: Any = document
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node.setdefault(key, {})
        if isinstance(node, list):
            node.insert(len(node) if last == "-" else int(last), operation["value"])
        else:
            node[last] = operation["value"]


def render(folder: Path) -> list[dict[str, Any]]:
    """The objects `kubectl kustomize folder` gives, for the features these kustomizations use."""
    kustomization = yaml.safe_load((folder / "kustomization.yaml").read_text())
    objects: list[dict[str, Any]] = []
    for entry in kustomization.get("resources", []):
        path = (folder / entry).resolve()
        objects += render(path) if path.is_dir() else _documents(path)
    for image in kustomization.get("images", []):
        for obj in objects:
            for container in _containers(obj):
                if container["image"].split(":")[0] == image["name"]:
                    container["image"] = f"{image.get('newName', image['name'])}:{image['newTag']}"
    for patch in kustomization.get("patches", []):
        target = patch["target"]
        for obj in objects:
            if obj["kind"] == target["kind"] and obj["metadata"]["name"] == target["name"]:
                _apply_json_patch(obj, yaml.safe_load((folder / patch["path"]).read_text()))
    return objects


def _containers(obj: dict[str, Any]) -> list[dict[str, Any]]:
    spec = obj.get("spec", {}).get("template", {}).get("spec", {})
    containers: list[dict[str, Any]] = spec.get("containers", [])
    return containers


def _by_kind(objects: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    kinds = [obj["kind"] for obj in objects]
    assert len(kinds) == len(set(kinds)), kinds
    return {obj["kind"]: obj for obj in objects}


@pytest.fixture(scope="module")
def base() -> dict[str, dict[str, Any]]:
    return _by_kind(render(K8S))


@pytest.fixture(scope="module")
def overlay() -> dict[str, dict[str, Any]]:
    return _by_kind(render(K8S / "overlays" / "model-pvc"))


def _env(container: dict[str, Any]) -> dict[str, str]:
    return {item["name"]: item["value"] for item in container["env"]}


def _settings_from(env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> Settings:
    """Settings exactly as the service builds them from this environment (raises if a value is invalid)."""
    assert set(env) <= ENV_NAMES, sorted(set(env) - ENV_NAMES)
    for name in ENV_NAMES:
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return Settings()


def _validate_fragment(definition: str, data: dict[str, Any]) -> None:
    """Validate a piece of an object (a Container) against the Kubernetes schema of its type."""
    folder = f"kubernetes-json-schema/v{K8S_VERSION}-local-strict"
    schema = kv_utils.schema_contents(f"{folder}/{definition}.json", K8S_VERSION)
    definitions = kv_utils.schema_contents(f"{folder}/_definitions.json", K8S_VERSION)
    registry = Resource.from_contents(definitions) @ (Resource.from_contents(schema) @ Registry())
    jsonschema.Draft202012Validator(schema, registry=registry).validate(data)


@pytest.mark.parametrize("folder", ["kubernetes", "kubernetes/overlays/model-pvc"])
def test_every_kubernetes_object_validates_against_the_api_schema(folder: str) -> None:
    objects = render(DEPLOY / folder)
    assert {obj["kind"] for obj in objects} >= {"Deployment", "Service", "HorizontalPodAutoscaler"}
    for obj in objects:
        kubernetes_validate.validate(obj, K8S_VERSION, strict=True)


def test_the_pod_runs_unprivileged_on_a_read_only_root(base: dict[str, dict[str, Any]]) -> None:
    pod = base["Deployment"]["spec"]["template"]["spec"]
    assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] != 0
    assert pod["automountServiceAccountToken"] is False
    (container,) = pod["containers"]
    security = container["securityContext"]
    assert security["readOnlyRootFilesystem"] is True and security["allowPrivilegeEscalation"] is False
    assert security["capabilities"]["drop"] == ["ALL"] and security.get("privileged", False) is False
    assert {"mountPath": "/tmp", "name": "tmp"} in container["volumeMounts"]  # the only writable path


def test_env_ports_probes_and_resources_follow_the_settings(
    base: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    pod = base["Deployment"]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    settings = _settings_from(_env(container), monkeypatch)
    port, grpc = container["ports"]
    assert port["containerPort"] == settings.port and settings.host == "0.0.0.0"
    assert (
        (grpc["name"], grpc["containerPort"]) == ("grpc", settings.grpc_port) == ("grpc", _image_grpc_port())
    )
    for probe, path in (
        ("livenessProbe", "/healthz"),
        ("readinessProbe", "/readyz"),
        ("startupProbe", "/readyz"),
    ):
        get = container[probe]["httpGet"]
        assert get["path"] == path and path in ROUTES and get["port"] == port["name"], probe
    startup = container["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 120  # load + compile + warm-up
    resources = container["resources"]
    assert resources["requests"]["cpu"] == resources["limits"]["cpu"] == str(settings.threads)
    assert _mebibytes(resources["limits"]["memory"]) >= _mebibytes(resources["requests"]["memory"])
    pre_stop = container["lifecycle"]["preStop"]["sleep"]["seconds"]
    assert pod["terminationGracePeriodSeconds"] > settings.shutdown_timeout_s + pre_stop
    assert PurePosixPath(settings.model_path) == PurePosixPath(Settings().model_path)  # the image's copy


def _image_grpc_port() -> int:
    """The image's own MRM_GRPC_PORT (its ENV line in the Dockerfile), which it also EXPOSEs."""
    dockerfile = (REPO / "Dockerfile").read_text()
    port = int(re.search(r"^\s*MRM_GRPC_PORT=(\d+)", dockerfile, re.M).group(1))  # type: ignore[union-attr]
    exposed = re.search(r"^EXPOSE (.+)$", dockerfile, re.M).group(1).split()  # type: ignore[union-attr]
    assert str(port) in exposed
    return port


def _mebibytes(quantity: str) -> float:
    number, unit = re.fullmatch(r"([0-9.]+)(Mi|Gi)", quantity).groups()  # type: ignore[union-attr]
    return float(number) * (1024 if unit == "Gi" else 1)


def test_service_hpa_and_pdb_select_the_deployments_pods(base: dict[str, dict[str, Any]]) -> None:
    deployment = base["Deployment"]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    (container,) = _containers(deployment)
    service = base["Service"]["spec"]
    assert service["selector"].items() <= labels.items()
    assert [p["targetPort"] for p in service["ports"]] == [p["name"] for p in container["ports"]]
    grpc = next(p for p in service["ports"] if p["targetPort"] == "grpc")
    assert grpc["appProtocol"] == "kubernetes.io/h2c"  # HTTP/2 cleartext: what gRPC without TLS speaks
    assert base["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"].items() <= labels.items()
    hpa = base["HorizontalPodAutoscaler"]["spec"]
    assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "monoresmatch"}
    assert [m["resource"]["name"] for m in hpa["metrics"]] == ["cpu"]
    assert 1 <= hpa["minReplicas"] <= hpa["maxReplicas"]


def test_the_pvc_overlay_mounts_the_model_read_only_where_the_settings_look(
    base: dict[str, dict[str, Any]], overlay: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    pod = overlay["Deployment"]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    mount = next(m for m in container["volumeMounts"] if m["name"] == "model")
    volume = next(v for v in pod["volumes"] if v["name"] == "model")
    assert volume["persistentVolumeClaim"] == {"claimName": "monoresmatch-model", "readOnly": True}
    assert overlay["PersistentVolumeClaim"]["metadata"]["name"] == "monoresmatch-model"
    assert mount["readOnly"] is True
    model_path = PurePosixPath(_settings_from(_env(container), monkeypatch).model_path)
    assert model_path.parent == PurePosixPath(mount["mountPath"])
    unchanged = copy.deepcopy(overlay["Deployment"])
    unchanged_pod = unchanged["spec"]["template"]["spec"]
    unchanged_pod["volumes"] = [v for v in pod["volumes"] if v["name"] != "model"]
    unchanged_pod["containers"][0]["volumeMounts"].remove(mount)
    assert unchanged == base["Deployment"]  # the overlay changes nothing else


def test_kserve_runtime_and_inference_service_field_by_field(monkeypatch: pytest.MonkeyPatch) -> None:
    (runtime,) = _documents(DEPLOY / "kserve" / "servingruntime.yaml")
    (isvc,) = _documents(DEPLOY / "kserve" / "inferenceservice.yaml")
    assert (runtime["apiVersion"], runtime["kind"]) == ("serving.kserve.io/v1alpha1", "ServingRuntime")
    assert (isvc["apiVersion"], isvc["kind"]) == ("serving.kserve.io/v1beta1", "InferenceService")
    assert set(runtime["spec"]) <= {"annotations", "supportedModelFormats", "protocolVersions", "containers"}
    assert runtime["spec"]["protocolVersions"] == ["v2", "grpc-v2"]
    predictor = isvc["spec"]["predictor"]
    assert set(predictor) <= {"minReplicas", "maxReplicas", "scaleMetric", "scaleTarget", "model"}
    assert predictor["scaleMetric"] == "cpu" and 0 < predictor["scaleTarget"] <= 100
    assert 1 <= predictor["minReplicas"] <= predictor["maxReplicas"]
    model = predictor["model"]
    assert set(model) == {"modelFormat", "runtime", "protocolVersion", "storageUri"}
    assert model["protocolVersion"] == "v2" and model["runtime"] == runtime["metadata"]["name"]
    assert model["modelFormat"] in [
        {k: f[k] for k in ("name", "version")} for f in runtime["spec"]["supportedModelFormats"]
    ]
    assert re.fullmatch(r"(pvc|s3|gs|https?)://\S+", model["storageUri"])
    assert isvc["metadata"]["annotations"]["serving.kserve.io/deploymentMode"] == "RawDeployment"
    (container,) = runtime["spec"]["containers"]
    assert container["name"] == "kserve-container"  # the name KServe injects the model mount into
    _validate_fragment("container-v1", container)
    settings = _settings_from(_env(container), monkeypatch)
    # KServe's convention: REST on 8080, gRPC on 8081 in the port named h2c.
    ports = [(p["name"], p["containerPort"]) for p in container["ports"]]
    assert (
        ports == [("http1", settings.port), ("h2c", settings.grpc_port)] == [("http1", 8080), ("h2c", 8081)]
    )
    assert PurePosixPath(settings.model_path).parent == PurePosixPath(
        "/mnt/models"
    )  # the storage initializer's
    for probe, path in (("livenessProbe", "/v2/health/live"), ("readinessProbe", "/v2/health/ready")):
        assert container[probe]["httpGet"] == {"path": path, "port": settings.port} and path in ROUTES
    assert runtime["spec"]["annotations"]["prometheus.kserve.io/port"] == str(settings.port)
    assert runtime["spec"]["annotations"]["prometheus.kserve.io/path"] in ROUTES


def test_compose_runs_replicas_behind_the_official_nginx(monkeypatch: pytest.MonkeyPatch) -> None:
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    depth, lb = compose["depth"], compose["lb"]
    env = {name: re.sub(r"\$\{\w+:-(\w+)\}", r"\1", value) for name, value in depth["environment"].items()}
    settings = _settings_from(env, monkeypatch)
    assert depth["read_only"] is True and depth["user"].split(":")[0] != "0"
    assert depth["healthcheck"]["test"] == ["CMD", "python", "-m", "service.healthcheck"]
    assert re.fullmatch(r"nginx:[\w.-]+", lb["image"])  # the official image
    source, target = lb["volumes"][0].split(":")[:2]
    assert target == "/etc/nginx/nginx.conf" and (REPO / source).is_file()
    conf = (REPO / source).read_text()
    assert re.search(rf"server depth:{settings.port}\b", conf)
    body_mib = int(re.search(r"client_max_body_size (\d+)m;", conf).group(1))  # type: ignore[union-attr]
    assert body_mib * 1024 * 1024 > settings.max_upload_bytes  # the service's own 413 stays the answer
    read_s = int(re.search(r"proxy_read_timeout (\d+)s;", conf).group(1))  # type: ignore[union-attr]
    assert read_s > settings.timeout_s  # the service's own 504 stays the answer
    assert "X-Request-Id" in conf
