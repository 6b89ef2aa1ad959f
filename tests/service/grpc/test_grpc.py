"""The Open Inference Protocol over gRPC through the real `tritonclient.grpc` against real servers on 127.0.0.1.

Answers are compared with REST v2's (`tritonclient.http`) from the same process: one session, one codec.
"""

from __future__ import annotations

import io
import socket
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from PIL import Image
from tritonclient.grpc import service_pb2, service_pb2_grpc
from tritonclient.utils import InferenceServerException

from service.engine.metrics import STAGES
from service.engine.session import DepthSession
from service.http.app import load_configured_session
from service.settings import Settings
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.service.conftest import SERVE, ServerProcess, free_port, ready_server
from tests.service.live import Gate, live_app, metric_value, model_settings, wait_for

MODEL = "monoresmatch"
UPLOAD_LIMIT = 4 * 1024 * 1024
MAX_PIXELS = 600_000  # the KITTI frame (465,750 px) fits; an 800x800 image does not


@pytest.fixture(scope="module")
def grpc_server(module_dir: ModuleDir, model_path: Path) -> Iterator[tuple[ServerProcess, str]]:
    """A ready `mrm-serve` with gRPC on a free port; yields the process and the gRPC address."""
    port = free_port()
    with ready_server(
        module_dir("grpc"),
        *("--model", str(model_path), "--provider", "cpu", "--max-upload-bytes", str(UPLOAD_LIMIT)),
        *("--max-pixels", str(MAX_PIXELS), "--max-concurrency", "1", "--queue-size", "2"),
        env={"MRM_GRPC_PORT": str(port)},
    ) as proc:
        yield proc, f"127.0.0.1:{port}"


@pytest.fixture()
def client(grpc_server: tuple[ServerProcess, str]) -> Iterator[tgrpc.InferenceServerClient]:
    with tgrpc.InferenceServerClient(grpc_server[1]) as c:
        yield c


@pytest.fixture()
def rest(grpc_server: tuple[ServerProcess, str]) -> Iterator[thttp.InferenceServerClient]:
    with thttp.InferenceServerClient(
        grpc_server[0].base_url.removeprefix("http://"), network_timeout=120
    ) as c:
        yield c


@pytest.fixture(scope="module")
def kitti_rgb() -> np.ndarray:
    return np.asarray(Image.open(KITTI_LEFT).convert("RGB"))


def _png(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()


def _grpc_input(name: str, data: np.ndarray) -> tgrpc.InferInput:
    datatype = "BYTES" if data.dtype == object else ("UINT8" if data.dtype == np.uint8 else "FP32")
    return tgrpc.InferInput(name, list(data.shape), datatype).set_data_from_numpy(data)


def _rest_input(name: str, data: np.ndarray) -> thttp.InferInput:
    datatype = "BYTES" if data.dtype == object else "UINT8"
    return thttp.InferInput(name, list(data.shape), datatype).set_data_from_numpy(data, binary_data=True)


def _code(exc: pytest.ExceptionInfo[InferenceServerException]) -> str:
    return str(exc.value.status())


def test_health_and_metadata_match_rest(
    client: tgrpc.InferenceServerClient, grpc_server: tuple[ServerProcess, str]
) -> None:
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(MODEL)
    assert not client.is_model_ready("another-model")
    server = client.get_server_metadata()
    assert server.name == MODEL and "binary_tensor_data" in server.extensions
    metadata = client.get_model_metadata(MODEL)
    (version,) = metadata.versions
    assert client.is_model_ready(MODEL, model_version=version)
    assert not client.is_model_ready(MODEL, model_version="999")
    rest_metadata = httpx.get(f"{grpc_server[0].base_url}/v2/models/{MODEL}", timeout=10).json()
    assert metadata.platform == rest_metadata["platform"] and [version] == rest_metadata["versions"]
    for tensors, rest_tensors in (
        (metadata.inputs, rest_metadata["inputs"]),
        (metadata.outputs, rest_metadata["outputs"]),
    ):
        assert [
            {"name": t.name, "datatype": t.datatype, "shape": list(t.shape)} for t in tensors
        ] == rest_tensors


@pytest.mark.parametrize("kind", ["image", "image_bytes"])
def test_infer_equals_rest_v2_on_the_same_image(
    client: tgrpc.InferenceServerClient, rest: thttp.InferenceServerClient, kitti_rgb: np.ndarray, kind: str
) -> None:
    data = kitti_rgb[None] if kind == "image" else np.array([_png(kitti_rgb)], dtype=object)
    outputs = ["disparity", "depth", "uncertainty"]
    result = client.infer(
        MODEL,
        [_grpc_input(kind, data)],
        request_id=f"req-{kind}",
        outputs=[tgrpc.InferRequestedOutput(name) for name in outputs],
        parameters={"focal_px": 700.0},
    )
    expected = rest.infer(
        MODEL,
        [_rest_input(kind, data)],
        outputs=[thttp.InferRequestedOutput(name, binary_data=True) for name in outputs],
        parameters={"focal_px": 700.0},
    )
    response = result.get_response()
    assert response.id == f"req-{kind}" and response.model_name == MODEL
    assert [(o.name, o.datatype, list(o.shape)) for o in response.outputs] == [
        (name, "FP32", [1, *kitti_rgb.shape[:2]]) for name in outputs
    ]
    assert response.parameters["focal_px"].double_param == 700.0
    for name in outputs:
        np.testing.assert_array_equal(result.as_numpy(name), expected.as_numpy(name))


@pytest.mark.parametrize(
    ("model", "version", "kind", "data", "code"),
    [
        ("another-model", "", "image", np.zeros((1, 32, 32, 3), np.uint8), "StatusCode.NOT_FOUND"),
        (MODEL, "999", "image", np.zeros((1, 32, 32, 3), np.uint8), "StatusCode.NOT_FOUND"),
        (MODEL, "", "image", np.zeros((1, 32, 32, 3), np.float32), "StatusCode.INVALID_ARGUMENT"),
        (MODEL, "", "image", np.zeros((32, 32, 3), np.uint8), "StatusCode.INVALID_ARGUMENT"),
        (MODEL, "", "image", np.zeros((1, 32, 32, 4), np.uint8), "StatusCode.INVALID_ARGUMENT"),
        (MODEL, "", "image", np.zeros((1, 800, 800, 3), np.uint8), "StatusCode.INVALID_ARGUMENT"),
        (MODEL, "", "pixels", np.zeros((1, 32, 32, 3), np.uint8), "StatusCode.INVALID_ARGUMENT"),
        (
            MODEL,
            "",
            "image_bytes",
            np.array([b"just some text"], dtype=object),
            "StatusCode.INVALID_ARGUMENT",
        ),
        (MODEL, "", "image", np.zeros((1, 1200, 1200, 3), np.uint8), "StatusCode.RESOURCE_EXHAUSTED"),
    ],
    ids=[
        "model",
        "version",
        "fp32",
        "no-batch",
        "four-channels",
        "max-pixels",
        "input-name",
        "text",
        "over-upload",
    ],
)
def test_bad_calls_get_the_status_of_their_rest_error(
    client: tgrpc.InferenceServerClient, model: str, version: str, kind: str, data: np.ndarray, code: str
) -> None:
    with pytest.raises(InferenceServerException) as error:
        client.infer(model, [_grpc_input(kind, data)], model_version=version)
    assert _code(error) == code, error.value.message()


def test_corrupt_image_bytes_are_invalid_argument_with_rests_message(
    client: tgrpc.InferenceServerClient, rest: thttp.InferenceServerClient
) -> None:
    data = np.array([KITTI_LEFT.read_bytes()[:20000]], dtype=object)
    with pytest.raises(InferenceServerException) as error:
        client.infer(MODEL, [_grpc_input("image_bytes", data)])
    with pytest.raises(InferenceServerException) as rest_error:
        rest.infer(MODEL, [_rest_input("image_bytes", data)])
    assert _code(error) == "StatusCode.INVALID_ARGUMENT" and rest_error.value.status() == "400"
    assert error.value.message().endswith(rest_error.value.message()), (error.value, rest_error.value)


def _raw_call(address: str, rgb: np.ndarray) -> grpc.RpcError | service_pb2.ModelInferResponse:
    """One ModelInfer over a plain grpcio stub (its error exposes the trailing metadata)."""
    tensor = service_pb2.ModelInferRequest.InferInputTensor(
        name="image", datatype="UINT8", shape=[1, *rgb.shape]
    )
    request = service_pb2.ModelInferRequest(
        model_name=MODEL, inputs=[tensor], raw_input_contents=[rgb.tobytes()]
    )
    with grpc.insecure_channel(address) as channel:
        try:
            return service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=60)
        except grpc.RpcError as exc:
            return exc


def test_a_full_queue_is_unavailable_with_retry_after_and_counted(model_path: Path) -> None:
    gate = Gate()
    port = free_port()
    settings = model_settings(model_path, max_concurrency=1, queue_size=0, grpc_port=port)
    address = f"127.0.0.1:{port}"
    rgb = np.zeros((32, 48, 3), np.uint8)
    burst = 4
    with live_app(settings, gate.loader) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)
        first: list[object] = []
        holder = threading.Thread(target=lambda: first.append(_raw_call(address, rgb)))
        holder.start()
        assert gate.entered.wait(timeout=30)
        refused = [_raw_call(address, rgb) for _ in range(burst)]
        gate.release()
        holder.join(timeout=60)
        metrics = httpx.get(f"{live.base_url}/metrics", timeout=10).text
    assert isinstance(first[0], service_pb2.ModelInferResponse) and gate.calls == 1
    for answer in refused:
        assert isinstance(answer, grpc.RpcError) and answer.code() == grpc.StatusCode.UNAVAILABLE, answer
        retry_after = dict(answer.trailing_metadata() or ())["retry-after"]
        assert int(retry_after) >= 1 and "server busy" in (answer.details() or "")
    assert metric_value(metrics, 'mrm_grpc_requests_total{code="UNAVAILABLE",method="ModelInfer"}') == burst
    assert metric_value(metrics, 'mrm_grpc_requests_total{code="OK",method="ModelInfer"}') == 1
    assert metric_value(metrics, "mrm_queue_wait_seconds_count") == 1
    for stage in ("decode", "inference", "encode"):
        assert metric_value(metrics, f'mrm_stage_seconds_count{{stage="{stage}"}}') == 1


def test_while_loading_ready_is_false_and_inference_unavailable(model_path: Path) -> None:
    loading = threading.Event()

    def slow_loader(settings: Settings) -> DepthSession:
        assert loading.wait(timeout=60)
        return load_configured_session(settings)

    port = free_port()
    with live_app(model_settings(model_path, grpc_port=port), slow_loader) as live:
        with tgrpc.InferenceServerClient(f"127.0.0.1:{port}") as client:
            assert client.is_server_live() and not client.is_server_ready()
            assert not client.is_model_ready(MODEL)
            answer = _raw_call(f"127.0.0.1:{port}", np.zeros((32, 32, 3), np.uint8))
            assert isinstance(answer, grpc.RpcError) and answer.code() == grpc.StatusCode.UNAVAILABLE
            assert int(dict(answer.trailing_metadata() or ())["retry-after"]) >= 1
            loading.set()
            assert wait_for(client.is_server_ready, 60)
        assert httpx.get(f"{live.base_url}/readyz").status_code == 200


def test_rest_and_grpc_inferences_all_feed_the_queue_wait_and_stage_metrics(
    client: tgrpc.InferenceServerClient,
    rest: thttp.InferenceServerClient,
    grpc_server: tuple[ServerProcess, str],
    kitti_rgb: np.ndarray,
) -> None:
    base_url = grpc_server[0].base_url
    names = ["mrm_queue_wait_seconds_count", *(f'mrm_stage_seconds_count{{stage="{s}"}}' for s in STAGES)]

    def counts() -> list[float]:
        text = httpx.get(f"{base_url}/metrics", timeout=10).text
        return [metric_value(text, name) for name in names]

    before = counts()
    png = _png(kitti_rgb)
    answer = httpx.post(
        f"{base_url}/v1/depth", content=png, headers={"content-type": "image/png"}, timeout=60
    )
    assert answer.status_code == 200, answer.text
    data = np.array([png], dtype=object)
    rest.infer(MODEL, [_rest_input("image_bytes", data)])
    client.infer(MODEL, [_grpc_input("image_bytes", data)])
    assert [after - earlier for after, earlier in zip(counts(), before, strict=True)] == [3.0] * len(names)


def test_a_grpc_port_in_use_is_a_one_line_error(tmp_path: Path, model_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [str(SERVE), "--model", str(model_path), "--port", str(free_port()), "--grpc-port", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
    assert done.returncode == 1, done
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(f"mrm-serve: error: cannot serve gRPC on 127.0.0.1:{port}") and "in use" in line
