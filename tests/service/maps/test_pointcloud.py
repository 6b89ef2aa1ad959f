"""format=ply and quantity=uncertainty of POST /v1/depth and mrm-predict, on the tiny graph and a real KITTI frame.

The PLY is parsed with numpy alone (header, then a structured dtype), and its points are checked against an
independent numpy computation from the tiny graph's known disparity (`tests.tiny_onnx`).
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.http.app import create_app
from service.maps.pointcloud import Intrinsics, point_cloud
from service.offline.predict import main as predict_main
from service.settings import Settings
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.service.conftest import wait_ready
from tests.tiny_onnx import tiny_disparity, tiny_uncertainty, write_tiny_model

BASELINE_M, FOCAL_RATIO = 0.54, 0.58  # tests.tiny_onnx's metadata
VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def parse_ply(body: bytes) -> tuple[list[str], np.ndarray]:
    """(header lines, vertices) of a binary little-endian PLY with exactly VERTEX's properties."""
    end = body.index(b"end_header\n") + len(b"end_header\n")
    header = body[:end].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    properties = [line.split()[1:] for line in header if line.startswith("property")]
    assert properties == [["float", "x"], ["float", "y"], ["float", "z"]] + [
        ["uchar", c] for c in ("red", "green", "blue")
    ]
    (count,) = (int(line.split()[2]) for line in header if line.startswith("element vertex"))
    assert len(body) - end == count * VERTEX.itemsize
    return header, np.frombuffer(body, dtype=VERTEX, offset=end)


def expected_points(
    rgb: np.ndarray, fx: float, fy: float, cx: float, cy: float, max_depth: float
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 xyz and (N, 3) uint8 colours, computed independently from the tiny graph's disparity."""
    disp = tiny_disparity(rgb[None])[0].astype(np.float64)
    v, u = np.mgrid[: rgb.shape[0], : rgb.shape[1]]
    z = fx * BASELINE_M / disp
    keep = (disp > 0) & (z <= max_depth)
    xyz = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)[keep]
    return xyz, rgb[keep]


def as_xyz(vertices: np.ndarray) -> np.ndarray:
    return np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=-1).astype(np.float64)


def as_rgb(vertices: np.ndarray) -> np.ndarray:
    return np.stack([vertices["red"], vertices["green"], vertices["blue"]], axis=-1)


@pytest.fixture(scope="module")
def kitti() -> tuple[bytes, np.ndarray]:
    data = KITTI_LEFT.read_bytes()
    return data, np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


@pytest.fixture(scope="module")
def client(model_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(model_path=model_path, provider="cpu"))) as test_client:
        wait_ready(test_client)
        yield test_client


@pytest.fixture(scope="module")
def noflip_client(module_dir: ModuleDir) -> Iterator[TestClient]:
    path = write_tiny_model(module_dir("noflip") / "noflip.onnx", flip=False)
    with TestClient(create_app(Settings(model_path=path, provider="cpu"))) as test_client:
        wait_ready(test_client)
        yield test_client


def post(client: TestClient, data: bytes, query: str) -> object:
    return client.post(f"/v1/depth?{query}", content=data, headers={"Content-Type": "image/png"})


def test_ply_points_match_an_independent_computation(client: TestClient, kitti) -> None:
    data, rgb = kitti
    camera = {"fx": 721.5, "fy": 700.25, "cx": 609.5, "cy": 172.8, "max_depth": 60.0}
    response = post(client, data, "format=ply&" + "&".join(f"{k}={v}" for k, v in camera.items()))
    assert response.status_code == 200 and response.headers["content-type"] == "application/x-ply"
    _, vertices = parse_ply(response.content)
    xyz, colours = expected_points(rgb, *camera.values())
    assert 0 < len(vertices) < rgb.shape[0] * rgb.shape[1]  # max_depth left some of the far points out
    assert int(response.headers["X-MRM-Points"]) == len(vertices) == len(xyz)
    np.testing.assert_allclose(as_xyz(vertices), xyz, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(as_rgb(vertices), colours)
    assert float(response.headers["X-MRM-Focal-Px"]) == camera["fx"]


def test_ply_defaults_are_the_training_focal_and_the_image_centre(client: TestClient, kitti) -> None:
    data, rgb = kitti
    height, width = rgb.shape[:2]
    response = post(client, data, "format=ply")
    header, vertices = parse_ply(response.content)
    focal = FOCAL_RATIO * width
    xyz, colours = expected_points(rgb, focal, focal, width / 2, height / 2, 80.0)
    np.testing.assert_allclose(as_xyz(vertices), xyz, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(as_rgb(vertices), colours)
    assert vertices["z"].max() <= 80.0
    comment = next(line for line in header if line.startswith("comment fx"))
    assert comment.split()[1:9:2] == ["fx", "fy", "cx", "cy"]
    assert [float(v) for v in comment.split()[2:9:2]] == pytest.approx([focal, focal, width / 2, height / 2])
    # focal_px alone sets fx (and fy); fx wins over focal_px
    by_focal = parse_ply(post(client, data, "format=ply&focal_px=500").content)[1]
    by_fx = parse_ply(post(client, data, "format=ply&focal_px=900&fx=500&fy=500").content)[1]
    np.testing.assert_array_equal(by_focal, by_fx)


def test_point_cloud_leaves_out_invalid_and_far_pixels() -> None:
    disp = np.array([[0.0, -1.0, np.nan, np.inf], [1.0, 2.0, 10.0, 0.5]], np.float32)
    rgb = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    camera = Intrinsics(fx=10.0, fy=20.0, cx=1.0, cy=0.5)
    vertices = point_cloud(disp, rgb, camera, baseline_m=1.0, max_depth_m=10.0)
    # z = 10 / d: 10 m (kept: max_depth is inclusive), 5 m, 1 m; d=0.5 is 20 m, beyond; row 0 is invalid
    np.testing.assert_allclose(vertices["z"], [10.0, 5.0, 1.0])
    np.testing.assert_allclose(vertices["x"], [(0 - 1) * 10 / 10, (1 - 1) * 5 / 10, (2 - 1) * 1 / 10])
    np.testing.assert_allclose(vertices["y"], [0.5 * 10 / 20, 0.5 * 5 / 20, 0.5 * 1 / 20])
    np.testing.assert_array_equal(as_rgb(vertices), rgb[1, :3])


@pytest.mark.parametrize(
    ("query", "words"),
    [
        ("format=ply&fx=-1", "fx"),
        ("format=ply&fx=inf", "fx"),
        ("format=ply&fy=0", "fy"),
        ("format=ply&cx=nan", "cx"),
        ("format=ply&max_depth=0", "max_depth"),
        ("format=ply&quantity=uncertainty", "format=ply"),
    ],
)
def test_bad_ply_parameters_are_a_422_with_a_string_detail(client: TestClient, kitti, query, words) -> None:
    response = post(client, kitti[0], query)
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert isinstance(detail, str) and words in detail


def test_ply_counts_against_max_output_bytes(model_path: Path, kitti) -> None:
    settings = Settings(model_path=model_path, provider="cpu", max_output_bytes=1_000_000)
    with TestClient(create_app(settings)) as small:
        wait_ready(small)
        response = post(small, kitti[0], "format=ply")
        assert response.status_code == 413 and "max_output_bytes" in response.json()["detail"]
        assert post(small, kitti[0], "format=png").status_code == 200


def test_uncertainty_is_served_in_every_format(client: TestClient, kitti) -> None:
    data, rgb = kitti
    expected = tiny_uncertainty(rgb[None])[0]
    npy = post(client, data, "quantity=uncertainty&format=npy")
    assert (npy.headers["X-MRM-Quantity"], npy.headers["X-MRM-Unit"]) == ("uncertainty", "px")
    np.testing.assert_array_equal(np.load(io.BytesIO(npy.content)), expected)
    png = post(client, data, "quantity=uncertainty&format=png")
    stored = np.asarray(Image.open(io.BytesIO(png.content)))
    np.testing.assert_array_equal(stored, np.rint(np.clip(expected * 256, 0, 65535)).astype(np.uint16))
    document = json.loads(post(client, data, "quantity=uncertainty&format=json").content)
    assert (document["quantity"], document["unit"]) == ("uncertainty", "px")
    assert document["uncertainty_px_mean"] == pytest.approx(float(expected.mean(dtype=np.float64)), rel=1e-6)
    colormap = post(client, data, "quantity=uncertainty&format=colormap")
    assert colormap.status_code == 200 and Image.open(io.BytesIO(colormap.content)).size == rgb.shape[1::-1]


def test_json_of_any_quantity_summarises_the_uncertainty(client: TestClient, kitti) -> None:
    data, rgb = kitti
    document = json.loads(post(client, data, "quantity=depth&format=json").content)
    mean = float(tiny_uncertainty(rgb[None])[0].mean(dtype=np.float64))
    assert document["quantity"] == "depth" and document["uncertainty_px_mean"] == pytest.approx(
        mean, rel=1e-6
    )


def test_a_no_flip_model_has_no_uncertainty(noflip_client: TestClient, kitti) -> None:
    response = post(noflip_client, kitti[0], "quantity=uncertainty")
    assert response.status_code == 422 and "--no-flip" in response.json()["detail"]
    document = json.loads(post(noflip_client, kitti[0], "format=json").content)
    assert "uncertainty_px_mean" not in document and document["quantity"] == "disparity"
    assert post(noflip_client, kitti[0], "format=ply").status_code == 200


def test_the_docs_state_the_point_formula(client: TestClient) -> None:
    operation = client.get("/openapi.json").json()["paths"]["/v1/depth"]["post"]
    assert "z = fx * baseline / d" in operation["description"]
    assert "x = (u - cx) * z / fx" in operation["description"]
    names = {p["name"] for p in operation["parameters"]}
    assert {"fx", "fy", "cx", "cy", "max_depth"} <= names


def test_mrm_predict_writes_the_same_ply_and_uncertainty(
    client: TestClient, model_path: Path, kitti, tmp_path: Path
) -> None:
    args = [str(KITTI_LEFT), "--model", str(model_path), "--provider", "cpu", "--output-dir", str(tmp_path)]
    assert predict_main([*args, "--format", "ply", "--fx", "700", "--max-depth", "50"]) == 0
    written = (tmp_path / f"{KITTI_LEFT.stem}_points.ply").read_bytes()
    assert written == post(client, kitti[0], "format=ply&fx=700&max_depth=50").content
    assert predict_main([*args, "--quantity", "uncertainty", "--format", "npy"]) == 0
    uncertainty = np.load(tmp_path / f"{KITTI_LEFT.stem}_uncertainty.npy")
    np.testing.assert_array_equal(uncertainty, tiny_uncertainty(kitti[1][None])[0])


def test_mrm_predict_refuses_bad_ply_options(model_path: Path, tmp_path: Path, capsys) -> None:
    args = [str(KITTI_LEFT), "--model", str(model_path), "--output-dir", str(tmp_path), "--format", "ply"]
    for extra in (["--fx", "-1"], ["--max-depth", "inf"], ["--quantity", "uncertainty"]):
        with pytest.raises(SystemExit) as exited:
            predict_main([*args, *extra])
        assert exited.value.code == 2
        assert capsys.readouterr().err.strip().count("\n") == 0
    assert not list(tmp_path.iterdir())
