"""KITTI calibration, Velodyne projection and list parsing, checked on the real samples in tests/data."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.eval import kitti
from tests.conftest import DATA

OBJECT = DATA / "kitti_object_lidar_sample" / "training"
KITTI2015_CALIB = DATA / "kitti2015_stereo_sample" / "calib_raw_2011_09_26" / "calib_cam_to_cam.txt"


def _image_shape(frame: str) -> tuple[int, int]:
    with Image.open(OBJECT / "image_2" / f"{frame}.png") as im:
        return im.size[1], im.size[0]


# README of tests/data: pixels with a projected point and their depth range (metres).
@pytest.mark.parametrize(
    ("frame", "n_px", "min_m", "max_m"),
    [("000000", 20209, 4.22, 72.73), ("000001", 18600, 4.77, 76.73), ("000002", 20164, 4.50, 79.21)],
)
def test_object_projection_matches_readme_counts(frame: str, n_px: int, min_m: float, max_m: float) -> None:
    calib = kitti.read_object_calib(OBJECT / "calib" / f"{frame}.txt")
    points = kitti.load_velodyne_points(OBJECT / "velodyne" / f"{frame}.bin")
    depth = kitti.object_depth_map(calib, points, _image_shape(frame))
    assert depth.shape == _image_shape(frame)
    valid = depth[depth > 0]
    assert valid.size == n_px
    assert valid.min() == pytest.approx(min_m, abs=0.005)
    assert valid.max() == pytest.approx(max_m, abs=0.005)


def test_object_projection_keeps_nearest_point_per_pixel() -> None:
    # Independent brute force: for every pixel hit by several points, the map holds their minimum w.
    calib = kitti.read_object_calib(OBJECT / "calib" / "000001.txt")
    points = kitti.load_velodyne_points(OBJECT / "velodyne" / "000001.bin").astype(np.float64)
    shape = _image_shape("000001")
    depth = kitti.object_depth_map(calib, points, shape)
    r0, tr = np.eye(4), np.eye(4)
    r0[:3, :3], tr[:3, :] = calib.r0_rect, calib.tr_velo_to_cam
    hom = np.c_[points[:, :3], np.ones(len(points))]
    proj = calib.p2 @ r0 @ tr @ hom.T
    best: dict[tuple[int, int], float] = {}
    for uw, vw, w in proj.T:
        if w <= 0.1:
            continue
        u, v = round(uw / w), round(vw / w)
        if 0 <= u < shape[1] and 0 <= v < shape[0]:
            best[(v, u)] = min(w, best.get((v, u), np.inf))
    expected = np.zeros(shape, dtype=np.float32)
    for (v, u), w in best.items():
        expected[v, u] = w
    np.testing.assert_array_equal(depth, expected)


@pytest.mark.parametrize(
    ("frame", "focal_px", "baseline_m"), [("000000", 707.0493, 0.5373), ("000001", 721.5377, 0.5327)]
)
def test_object_focal_baseline(frame: str, focal_px: float, baseline_m: float) -> None:
    f, b = kitti.read_object_calib(OBJECT / "calib" / f"{frame}.txt").focal_baseline
    assert f == pytest.approx(focal_px)
    assert b == pytest.approx(baseline_m, abs=5e-5)


def test_raw_focal_baseline_from_cam_to_cam() -> None:
    focal_px, baseline_m = kitti.raw_focal_baseline(KITTI2015_CALIB)
    assert focal_px == pytest.approx(721.5377)
    # (P_rect_02[0,3] - P_rect_03[0,3]) / fx, README value 0.53273 m.
    assert baseline_m == pytest.approx((44.85728 + 339.5242) / 721.5377)
    assert baseline_m == pytest.approx(0.53273, abs=5e-6)


def test_read_calib_file_skips_non_numeric_values() -> None:
    calib = kitti.read_calib_file(KITTI2015_CALIB)
    assert "calib_time" not in calib
    assert calib["S_rect_02"].tolist() == [1242.0, 375.0]
    assert calib["P_rect_02"].shape == (12,)


def test_width_to_focal_table_is_monodepths() -> None:
    assert dict(kitti.WIDTH_TO_FOCAL_PX) == {1242: 721.5377, 1241: 718.856, 1224: 707.0493, 1238: 718.3351}


def test_load_velodyne_points_rejects_truncated_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bin"
    np.arange(7, dtype=np.float32).tofile(bad)
    with pytest.raises(ValueError, match="multiple of 4"):
        kitti.load_velodyne_points(bad)
    # the sample scan is cropped to the camera's view (tests/data/README.md): 21208 of its 115384 points
    assert kitti.load_velodyne_points(OBJECT / "velodyne" / "000000.bin").shape == (21208, 4)


# --------------------------------------------------------------------------- raw layout (generate_depth_map)


def _write_raw_calib(
    calib_dir: Path, p2: np.ndarray, p3: np.ndarray, r_rect: np.ndarray, velo: np.ndarray
) -> None:
    """A KITTI raw calibration folder: P_rect_02/03, R_rect_00 and the Velodyne->camera [R|T]."""
    calib_dir.mkdir(parents=True, exist_ok=True)

    def fmt(a: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.ravel(a))

    (calib_dir / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\n"
        f"R_rect_00: {fmt(r_rect)}\nP_rect_02: {fmt(p2)}\nP_rect_03: {fmt(p3)}\n"
    )
    (calib_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(velo[:, :3])}\nT: {fmt(velo[:, 3])}\n"
    )


def _monodepth_generate_depth_map(calib_dir: Path, velo_file: Path, im_shape: tuple[int, int]) -> np.ndarray:
    """Line-by-line transcription of monodepth's generate_depth_map(cam=2, interp=False, vel_depth=True)."""
    cam2cam = kitti.read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo2cam_c = kitti.read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    velo2cam = np.hstack((velo2cam_c["R"].reshape(3, 3), velo2cam_c["T"][..., np.newaxis]))
    velo2cam = np.vstack((velo2cam, np.array([0, 0, 0, 1.0])))
    r_cam2rect = np.eye(4)
    r_cam2rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    p_rect = cam2cam["P_rect_02"].reshape(3, 4)
    p_velo2im = np.dot(np.dot(p_rect, r_cam2rect), velo2cam)
    velo = np.fromfile(velo_file, dtype=np.float32).reshape(-1, 4)
    velo[:, 3] = 1.0
    velo = velo[velo[:, 0] >= 0, :]
    velo_pts_im = np.dot(p_velo2im, velo.T).T
    velo_pts_im[:, :2] = velo_pts_im[:, :2] / velo_pts_im[:, 2][..., np.newaxis]
    velo_pts_im[:, 2] = velo[:, 0]
    velo_pts_im[:, 0] = np.round(velo_pts_im[:, 0]) - 1
    velo_pts_im[:, 1] = np.round(velo_pts_im[:, 1]) - 1
    val_inds = (velo_pts_im[:, 0] >= 0) & (velo_pts_im[:, 1] >= 0)
    val_inds = val_inds & (velo_pts_im[:, 0] < im_shape[1]) & (velo_pts_im[:, 1] < im_shape[0])
    velo_pts_im = velo_pts_im[val_inds, :]
    depth = np.zeros(im_shape)
    depth[velo_pts_im[:, 1].astype(int), velo_pts_im[:, 0].astype(int)] = velo_pts_im[:, 2]
    n = depth.shape[1]
    inds = velo_pts_im[:, 1] * (n - 1) + velo_pts_im[:, 0] - 1
    dupe_inds = [item for item, count in Counter(inds).items() if count > 1]
    for dd in dupe_inds:
        pts = np.where(inds == dd)[0]
        x_loc = int(velo_pts_im[pts[0], 0])
        y_loc = int(velo_pts_im[pts[0], 1])
        depth[y_loc, x_loc] = velo_pts_im[pts, 2].min()
    depth[depth < 0] = 0
    return depth


def test_generate_depth_map_matches_monodepth_transcription(tmp_path: Path) -> None:
    # Real scan and calibration (object frame 000001 re-written in the raw layout).
    calib = kitti.read_object_calib(OBJECT / "calib" / "000001.txt")
    _write_raw_calib(tmp_path, calib.p2, calib.p3, calib.r0_rect, calib.tr_velo_to_cam)
    velo = OBJECT / "velodyne" / "000001.bin"
    shape = _image_shape("000001")
    depth = kitti.generate_depth_map(tmp_path, velo, shape)
    expected = _monodepth_generate_depth_map(tmp_path, velo, shape).astype(np.float32)
    np.testing.assert_array_equal(depth, expected)
    # round() - 1 and x >= 0 instead of the README's round() and w > 0.1: a few more pixels than its 18600.
    assert 18600 < np.count_nonzero(depth) < 18700


def _synthetic_raw(tmp_path: Path, points_rc_depth: list[tuple[int, int, float]]) -> Path:
    """Calibration where camera (X, Y, Z) = Velodyne (y, z, x) and P = [I|0], plus a scan whose points land
    on the given (row, col) after monodepth's round() - 1, with Velodyne x = depth."""
    perm = np.array([[0.0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0]])
    identity = np.eye(3, 4)
    _write_raw_calib(tmp_path, identity, identity, np.eye(3), perm)
    pts = np.array([[d, (c + 1) * d, (r + 1) * d, 0.5] for r, c, d in points_rc_depth], dtype=np.float32)
    pts.tofile(tmp_path / "scan.bin")
    return tmp_path / "scan.bin"


def test_generate_depth_map_sub2ind_quirk(tmp_path: Path) -> None:
    # On a 3x4 image, (0, 3) and (1, 0) share monodepth's index row*(n-1)+col-1 = 2: the pixel of the group's
    # first point gets the group's minimum; (2, 2) is a true duplicate and keeps the nearer point.
    scan = _synthetic_raw(tmp_path, [(0, 3, 5.0), (1, 0, 2.0), (2, 2, 7.0), (2, 2, 4.0)])
    depth = kitti.generate_depth_map(tmp_path, scan, (3, 4))
    expected = np.zeros((3, 4), dtype=np.float32)
    expected[0, 3], expected[1, 0], expected[2, 2] = 2.0, 2.0, 4.0
    np.testing.assert_array_equal(depth, expected)

    scan = _synthetic_raw(tmp_path, [(1, 0, 2.0), (0, 3, 5.0)])  # other order: (1, 0) is first, (0, 3) kept
    depth = kitti.generate_depth_map(tmp_path, scan, (3, 4))
    assert depth[0, 3] == 5.0 and depth[1, 0] == 2.0


def test_generate_depth_map_drops_points_behind_and_outside(tmp_path: Path) -> None:
    scan = _synthetic_raw(tmp_path, [(1, 1, 3.0), (1, 1, -3.0), (5, 1, 3.0), (1, -1, 3.0)])
    depth = kitti.generate_depth_map(tmp_path, scan, (3, 4))
    assert np.count_nonzero(depth) == 1 and depth[1, 1] == 3.0


# ------------------------------------------------------------------------------------------------ Eigen list


def test_read_eigen_test_list(tmp_path: Path) -> None:
    listing = tmp_path / "eigen_test_files.txt"
    listing.write_text(
        "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg "
        "2011_09_26/2011_09_26_drive_0002_sync/image_03/data/0000000069.jpg\n"
        "\n"
        "2011_09_28/2011_09_28_drive_0002_sync/image_02/data/0000000343.png\n"
    )
    first, second = kitti.read_eigen_test_list(listing)
    assert (first.line_no, second.line_no) == (1, 3)
    assert first.date == "2011_09_26" and first.drive == "2011_09_26_drive_0002_sync" and first.cam == 2
    assert first.frame == "0000000069"
    assert first.velodyne == "2011_09_26/2011_09_26_drive_0002_sync/velodyne_points/data/0000000069.bin"
    assert first.frame_id == "2011_09_26_drive_0002_sync_0000000069"
    assert second.image.endswith("0000000343.png")


def test_read_eigen_test_list_names_bad_line(tmp_path: Path) -> None:
    listing = tmp_path / "list.txt"
    listing.write_text("2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg\nnot/a/path.jpg\n")
    with pytest.raises(ValueError, match=r"list\.txt:2"):
        kitti.read_eigen_test_list(listing)
