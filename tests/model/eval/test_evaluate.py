"""`mrm-evaluate --predictions` end to end on the real KITTI samples of tests/data."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.eval import kitti
from model.eval.evaluate import main
from tests.conftest import DATA

K2015 = DATA / "kitti2015_stereo_sample"
K2015_CALIB = K2015 / "calib_raw_2011_09_26" / "calib_cam_to_cam.txt"
OBJECT = DATA / "kitti_object_lidar_sample"
DEPTH_KEYS = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]


def _gt_disp_2015() -> np.ndarray:
    with Image.open(K2015 / "training" / "disp_occ_0" / "000046_10.png") as im:
        return np.array(im).astype(np.float64) / 256.0


def _readme_object_depth(frame: str) -> np.ndarray:
    """Independent numpy version of the README projection: P2·R0·Tr·X, w > 0.1, round, nearest point."""
    calib = kitti.read_calib_file(OBJECT / "training" / "calib" / f"{frame}.txt")
    r0, tr = np.eye(4), np.eye(4)
    r0[:3, :3] = calib["R0_rect"].reshape(3, 3)
    tr[:3, :] = calib["Tr_velo_to_cam"].reshape(3, 4)
    pts = np.fromfile(OBJECT / "training" / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
    proj = calib["P2"].reshape(3, 4) @ r0 @ tr @ np.c_[pts[:, :3], np.ones(len(pts))].T
    with Image.open(OBJECT / "training" / "image_2" / f"{frame}.png") as im:
        w_img, h_img = im.size
    w = proj[2]
    u, v = np.round(proj[0] / w), np.round(proj[1] / w)
    keep = (w > 0.1) & (u >= 0) & (v >= 0) & (u < w_img) & (v < h_img)
    order = np.argsort(-w[keep])  # far first, so the nearest point is written last
    depth = np.zeros((h_img, w_img))
    depth[v[keep][order].astype(int), u[keep][order].astype(int)] = w[keep][order]
    return depth


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def _last_line(err: str) -> str:
    return err.strip().splitlines()[-1]


# ----------------------------------------------------------------------------------------------- kitti2015


def test_kitti2015_gt_as_prediction(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    preds = tmp_path / "preds"
    preds.mkdir()
    np.save(preds / "000046_10.npy", _gt_disp_2015().astype(np.float32))
    out_json = tmp_path / "out" / "metrics.json"
    argv = ["--predictions", str(preds), "--dataset", "kitti2015", "--data-root", str(K2015)]
    code, out, _ = _run([*argv, "--calib", str(K2015_CALIB), "--output", str(out_json)], capsys)
    assert code == 0
    metrics = json.loads(out_json.read_text())
    assert list(metrics) == [*DEPTH_KEYS, "d1_all", "n_images"]
    assert metrics["n_images"] == 1
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "d1_all"):
        assert metrics[key] == pytest.approx(0.0, abs=1e-6)
    assert metrics["a1"] == metrics["a2"] == metrics["a3"] == 1.0
    assert "abs_rel" in out and "d1_all" in out and "(1 images)" in out
    assert not list(out_json.parent.glob(".*.tmp"))  # atomic write left no temporary file


@pytest.mark.parametrize("use_calib", [True, False])
def test_kitti2015_scaled_prediction(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], use_calib: bool
) -> None:
    k = 1.1
    gt = _gt_disp_2015()
    np.save(tmp_path / "000046_10.npy", (k * gt).astype(np.float32))
    out_json = tmp_path / "metrics.json"
    argv = ["--predictions", str(tmp_path), "--dataset", "kitti2015", "--data-root", str(K2015)]
    argv += ["--output", str(out_json)] + (["--calib", str(K2015_CALIB)] if use_calib else [])
    assert _run(argv, capsys)[0] == 0
    metrics = json.loads(out_json.read_text())
    valid = gt[gt > 0]
    # focal * baseline: calibration file (0.53273 m) or monodepth's width_to_focal[1242] with 0.54 m.
    fb = 721.5377 * ((44.85728 + 339.5242) / 721.5377 if use_calib else 0.54)
    gt_depth = fb / valid
    r = 1 - 1 / k
    assert metrics["abs_rel"] == pytest.approx(r, rel=1e-5)
    assert metrics["rmse"] == pytest.approx(r * math.sqrt(np.mean(gt_depth**2)), rel=1e-5)
    assert metrics["rmse_log"] == pytest.approx(math.log(k), rel=1e-5)
    assert metrics["a1"] == 1.0
    # |Δd| = 0.1·d is always > 5 %, and > 3 px exactly where d > 30 px.
    assert metrics["d1_all"] == pytest.approx(np.mean(valid > 30.0))
    assert 0.2 < metrics["d1_all"] < 0.8


# -------------------------------------------------------------------------------------------- kitti-object


def _object_predictions(directory: Path, k: float) -> None:
    directory.mkdir(exist_ok=True)
    for frame in ("000000", "000001", "000002"):
        calib = kitti.read_object_calib(OBJECT / "training" / "calib" / f"{frame}.txt")
        focal_px, baseline_m = calib.focal_baseline
        depth = _readme_object_depth(frame)
        with np.errstate(divide="ignore"):
            disp = np.where(depth > 0, k * focal_px * baseline_m / depth, 0.0)
        np.save(directory / f"{frame}.npy", disp.astype(np.float32))


def test_kitti_object_gt_as_prediction(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _object_predictions(tmp_path / "p", 1.0)
    out_json = tmp_path / "m.json"
    argv = ["--predictions", str(tmp_path / "p"), "--dataset", "kitti-object", "--data-root", str(OBJECT)]
    code, out, _ = _run([*argv, "--output", str(out_json)], capsys)
    assert code == 0
    assert "(3 images)" in out and "d1_all" not in out
    metrics = json.loads(out_json.read_text())
    assert list(metrics) == [*DEPTH_KEYS, "n_images"]  # no D1 without GT disparity
    assert metrics["n_images"] == 3
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert metrics[key] == pytest.approx(0.0, abs=1e-5)
    assert metrics["a1"] == 1.0


def test_kitti_object_scaled_prediction_with_list(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    k = 1.5
    _object_predictions(tmp_path / "p", k)
    listing = tmp_path / "val.txt"
    listing.write_text("000001\ntraining/image_2/000002.png\n")  # bare name or path, as KITTI lists have
    out_json = tmp_path / "m.json"
    argv = ["--predictions", str(tmp_path / "p"), "--dataset", "kitti-object", "--data-root", str(OBJECT)]
    assert _run([*argv, "--filenames", str(listing), "--output", str(out_json)], capsys)[0] == 0
    metrics = json.loads(out_json.read_text())
    assert metrics["n_images"] == 2
    assert metrics["abs_rel"] == pytest.approx(1 - 1 / k, rel=1e-5)
    assert metrics["rmse_log"] == pytest.approx(math.log(k), rel=1e-5)
    assert (metrics["a1"], metrics["a2"], metrics["a3"]) == (0.0, 1.0, 1.0)


# ----------------------------------------------------------------------------------------------------- eigen


def test_eigen_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A one-frame KITTI raw tree built from object frame 000001 (image, scan, calibration in the raw format).
    root = tmp_path / "raw"
    date, drive, frame = "2011_09_26", "2011_09_26_drive_0002_sync", "0000000069"
    (root / date / drive / "image_02" / "data").mkdir(parents=True)
    (root / date / drive / "velodyne_points" / "data").mkdir(parents=True)
    shutil.copy(
        OBJECT / "training" / "image_2" / "000001.png", root / date / drive / "image_02/data" / f"{frame}.png"
    )
    shutil.copy(
        OBJECT / "training" / "velodyne" / "000001.bin",
        root / date / drive / "velodyne_points/data" / f"{frame}.bin",
    )
    calib = kitti.read_object_calib(OBJECT / "training" / "calib" / "000001.txt")

    def fmt(a: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.ravel(a))

    (root / date / "calib_cam_to_cam.txt").write_text(
        f"R_rect_00: {fmt(calib.r0_rect)}\nP_rect_02: {fmt(calib.p2)}\nP_rect_03: {fmt(calib.p3)}\n"
    )
    (root / date / "calib_velo_to_cam.txt").write_text(
        f"R: {fmt(calib.tr_velo_to_cam[:, :3])}\nT: {fmt(calib.tr_velo_to_cam[:, 3])}\n"
    )
    # The list says .jpg (monodepth's converted copy); the .png next to it is used.
    (root / "eigen_test_files.txt").write_text(
        f"{date}/{drive}/image_02/data/{frame}.jpg {date}/{drive}/image_03/data/{frame}.jpg\n"
    )
    depth = kitti.generate_depth_map(
        root / date, root / date / drive / "velodyne_points/data" / f"{frame}.bin", (375, 1242)
    )
    focal_px, baseline_m = calib.focal_baseline
    preds = tmp_path / "preds"
    preds.mkdir()
    with np.errstate(divide="ignore"):
        disp = np.where(depth > 0, 2.0 * focal_px * baseline_m / depth.astype(np.float64), 0.0)
    np.save(preds / f"{drive}_{frame}.npy", disp)
    out_json = tmp_path / "m.json"
    argv = [
        "--predictions",
        str(preds),
        "--dataset",
        "eigen",
        "--data-root",
        str(root),
        "--output",
        str(out_json),
    ]
    assert _run(argv, capsys)[0] == 0
    metrics = json.loads(out_json.read_text())
    assert metrics["n_images"] == 1
    assert metrics["abs_rel"] == pytest.approx(0.5, rel=1e-6)
    assert metrics["rmse_log"] == pytest.approx(math.log(2.0), rel=1e-6)


# ------------------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        ([], "required"),
        (["--predictions", "p", "--model", "m.pt", "--dataset", "eigen", "--data-root", "."], "not allowed"),
        (["--predictions", "p", "--dataset", "nyu", "--data-root", "."], "invalid choice"),
        (
            ["--predictions", "p", "--dataset", "eigen", "--data-root", ".", "--post-process"],
            ".pt checkpoints only",
        ),
        (["--model", "m.h5", "--dataset", "eigen", "--data-root", "."], ".pt checkpoint or an .onnx"),
        (
            ["--predictions", "p", "--dataset", "eigen", "--data-root", ".", "--calib", "c.txt"],
            "kitti2015 only",
        ),
        (["--model", "m.pt", "--dataset", "eigen", "--data-root", ".", "--height", "384"], "both --height"),
    ],
)
def test_bad_arguments_give_one_line(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(argv, capsys)
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1
    assert err.startswith("mrm-evaluate: error:") and needle in err


def test_missing_prediction_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--predictions", str(tmp_path), "--dataset", "kitti2015", "--data-root", str(K2015)]
    code, _, err = _run(argv, capsys)
    assert code == 1
    assert "000046_10.npy" in _last_line(err) and _last_line(err).startswith("mrm-evaluate: error:")


def test_missing_listed_image_names_file_and_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    listing = tmp_path / "list.txt"
    listing.write_text("training/image_2/000000.png\n\ntraining/image_2/000009.png\n")
    argv = ["--predictions", str(tmp_path), "--dataset", "kitti-object", "--data-root", str(OBJECT)]
    code, _, err = _run([*argv, "--filenames", str(listing)], capsys)
    assert code == 1
    assert "000009.png" in _last_line(err) and f"{listing}:3" in _last_line(err)


def test_wrong_prediction_shape(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    np.save(tmp_path / "000046_10.npy", np.ones((384, 1280), dtype=np.float32))
    argv = ["--predictions", str(tmp_path), "--dataset", "kitti2015", "--data-root", str(K2015)]
    code, _, err = _run(argv, capsys)
    assert code == 1
    assert "(384, 1280)" in _last_line(err) and "(375, 1242)" in _last_line(err)
