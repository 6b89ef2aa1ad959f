"""KITTI file formats and LiDAR ground truth for evaluation (torch-free, numpy only).

Two layouts are supported:

- **KITTI raw** (the Eigen split): per-date `calib_cam_to_cam.txt` / `calib_velo_to_cam.txt`, Velodyne scans
  under `<date>/<drive>/velodyne_points/data/<frame>.bin`. The ground truth is monodepth's
  `generate_depth_map` (MD `utils/evaluation_utils.py`), replicated with its quirks so that the numbers match
  the published ones (docs/network.md#evaluation-protocol).
- **KITTI object** (`training/{image_2,velodyne,calib}`): one calib file per frame with `P0..P3`, `R0_rect`,
  `Tr_velo_to_cam`. The ground truth is the plain projection described in `tests/data/README.md`.

Units: depth in metres, focal length and disparity in pixels, baseline in metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

# Focal length (px) of KITTI camera 2 by image width, from monodepth's `evaluation_utils.py` (used by its
# KITTI 2015 path together with a 0.54 m baseline when no calibration file is at hand).
WIDTH_TO_FOCAL_PX: Mapping[int, float] = MappingProxyType(
    {1242: 721.5377, 1241: 718.856, 1224: 707.0493, 1238: 718.3351}
)
#: KITTI's stereo baseline (m), the nominal one of its rig.
KITTI_BASELINE_M = 0.54
#: KITTI camera 2's focal length / image width at its 1242-column frames: with the baseline, the camera the
#: export's metadata and mrm-weights assume when a checkpoint names none (torch-free, for every layer above).
KITTI_FOCAL_RATIO = WIDTH_TO_FOCAL_PX[1242] / 1242.0


def read_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI `key: v1 v2 ...` calibration file into float64 vectors.

    Lines whose value is not a list of numbers (e.g. `calib_time: 09-Jan-2012 13:57:47`) and blank lines are
    skipped, as monodepth's `read_calib_file` does (it keeps them as strings, which nothing uses).
    Raises `ValueError` if a non-blank line has no `:`.
    """
    data: dict[str, np.ndarray] = {}
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f, start=1):
            if not line.strip():
                continue
            if ":" not in line:
                raise ValueError(f"{path}:{line_no}: expected 'key: values', got {line.strip()!r}")
            key, value = line.split(":", 1)
            try:
                data[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
            except ValueError:
                continue
    return data


def _matrix(
    calib: Mapping[str, np.ndarray], key: str, shape: tuple[int, int], path: str | Path
) -> np.ndarray:
    """`calib[key]` reshaped to `shape`; `KeyError`/`ValueError` naming the file when absent or mis-sized."""
    if key not in calib:
        raise KeyError(f"{path}: no numeric entry {key!r}")
    values = calib[key]
    if values.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: {key} has {values.size} values, expected {shape[0] * shape[1]}")
    return values.reshape(shape)


def focal_baseline_from_projections(p_left: np.ndarray, p_right: np.ndarray) -> tuple[float, float]:
    """(focal_px, baseline_m) from two rectified 3x4 projection matrices (camera 2 = left, camera 3 = right).

    As monodepth's `get_focal_length_baseline`: b_k = P_k[0,3] / -P_k[0,0], baseline = b_right - b_left,
    focal = P_left[0,0].
    """
    b_left = p_left[0, 3] / -p_left[0, 0]
    b_right = p_right[0, 3] / -p_right[0, 0]
    return float(p_left[0, 0]), float(b_right - b_left)


def raw_focal_baseline(cam_to_cam_path: str | Path, cam: int = 2) -> tuple[float, float]:
    """(focal_px of camera `cam`, baseline_m between cameras 2 and 3) from a KITTI raw `calib_cam_to_cam.txt`.

    The same file format is used by KITTI 2015's `calib_cam_to_cam/<seq>.txt`.
    """
    calib = read_calib_file(cam_to_cam_path)
    p2 = _matrix(calib, "P_rect_02", (3, 4), cam_to_cam_path)
    p3 = _matrix(calib, "P_rect_03", (3, 4), cam_to_cam_path)
    _, baseline_m = focal_baseline_from_projections(p2, p3)
    return float((p2 if cam == 2 else p3)[0, 0]), baseline_m


def load_velodyne_points(path: str | Path) -> np.ndarray:
    """A Velodyne scan as an (N, 4) float32 array (x forward, y left, z up in metres; reflectance)."""
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise ValueError(f"{path}: {raw.size} float32 values is not a multiple of 4 (x, y, z, reflectance)")
    return raw.reshape(-1, 4)


def _sub2ind_monodepth(width: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """monodepth's `sub2ind`, kept wrong on purpose: `row*(n-1) + col - 1`.

    It maps the last column of row r and the first column of row r+1 to the same index, so those two pixels
    count as "duplicates" below. Replicated because it changes the published Eigen numbers
    (docs/network.md#evaluation-protocol).
    """
    return rows * (width - 1) + cols - 1


def generate_depth_map(
    calib_dir: str | Path, velo_path: str | Path, im_shape: tuple[int, int], cam: int = 2
) -> np.ndarray:
    """Sparse GT depth (H, W) float32 in metres from a KITTI raw Velodyne scan; 0 = no measurement.

    A faithful port of monodepth's `generate_depth_map(calib_dir, velo, im_shape, cam, interp=False,
    vel_depth=True)`: points with x >= 0 are projected with P_rect_0{cam} · R_rect_00 · [R|T]_velo_to_cam, the
    depth is the Velodyne x coordinate, pixel coordinates are round() - 1 and kept inside the image, and for
    each group of points sharing a (quirky, see `_sub2ind_monodepth`) index the pixel of the group's first
    point gets the group's minimum depth.
    """
    calib_dir = Path(calib_dir)
    cam_to_cam_path = calib_dir / "calib_cam_to_cam.txt"
    velo_to_cam_path = calib_dir / "calib_velo_to_cam.txt"
    cam2cam = read_calib_file(cam_to_cam_path)
    velo2cam_calib = read_calib_file(velo_to_cam_path)

    velo2cam = np.eye(4)
    velo2cam[:3, :3] = _matrix(velo2cam_calib, "R", (3, 3), velo_to_cam_path)
    velo2cam[:3, 3] = _matrix(velo2cam_calib, "T", (3, 1), velo_to_cam_path)[:, 0]
    r_cam2rect = np.eye(4)
    r_cam2rect[:3, :3] = _matrix(cam2cam, "R_rect_00", (3, 3), cam_to_cam_path)
    p_rect = _matrix(cam2cam, f"P_rect_0{cam}", (3, 4), cam_to_cam_path)
    p_velo2im = p_rect @ r_cam2rect @ velo2cam  # (3, 4)

    velo = load_velodyne_points(velo_path).astype(np.float64)
    velo[:, 3] = 1.0  # homogeneous coordinates
    velo = velo[velo[:, 0] >= 0, :]

    pts_im = (p_velo2im @ velo.T).T  # (N, 3): u·w, v·w, w
    pts_im[:, :2] = pts_im[:, :2] / pts_im[:, 2:3]
    pts_im[:, 2] = velo[:, 0]  # vel_depth=True: depth is the Velodyne x, not the camera z

    pts_im[:, 0] = np.round(pts_im[:, 0]) - 1
    pts_im[:, 1] = np.round(pts_im[:, 1]) - 1
    height, width = im_shape
    inside = (pts_im[:, 0] >= 0) & (pts_im[:, 1] >= 0) & (pts_im[:, 0] < width) & (pts_im[:, 1] < height)
    pts_im = pts_im[inside, :]
    cols = pts_im[:, 0].astype(np.int64)
    rows = pts_im[:, 1].astype(np.int64)
    depth_m = pts_im[:, 2]

    depth = np.zeros((height, width), dtype=np.float64)
    depth[rows, cols] = depth_m  # with repeated pixels numpy keeps the last write, as in monodepth

    inds = _sub2ind_monodepth(width, rows, cols)
    order = np.argsort(inds, kind="stable")
    _, first, counts = np.unique(inds, return_index=True, return_counts=True)
    group_start = np.concatenate(([0], np.cumsum(counts)[:-1]))
    group_min = np.minimum.reduceat(depth_m[order], group_start) if inds.size else depth_m
    dupes = counts > 1
    depth[rows[first[dupes]], cols[first[dupes]]] = group_min[dupes]
    return depth.astype(np.float32)


@dataclass(frozen=True)
class ObjectCalib:
    """KITTI object calibration (one file per frame): rectified projections and the Velodyne-to-camera map."""

    p2: np.ndarray  # (3, 4) left colour camera
    p3: np.ndarray  # (3, 4) right colour camera
    r0_rect: np.ndarray  # (3, 3)
    tr_velo_to_cam: np.ndarray  # (3, 4)

    @property
    def focal_baseline(self) -> tuple[float, float]:
        """(focal_px, baseline_m) of the camera 2 / camera 3 pair."""
        return focal_baseline_from_projections(self.p2, self.p3)


def read_object_calib(path: str | Path) -> ObjectCalib:
    """Read a KITTI object `calib/<frame>.txt`."""
    calib = read_calib_file(path)
    return ObjectCalib(
        p2=_matrix(calib, "P2", (3, 4), path),
        p3=_matrix(calib, "P3", (3, 4), path),
        r0_rect=_matrix(calib, "R0_rect", (3, 3), path),
        tr_velo_to_cam=_matrix(calib, "Tr_velo_to_cam", (3, 4), path),
    )


def object_depth_map(
    calib: ObjectCalib, points: np.ndarray, im_shape: tuple[int, int], min_w: float = 0.1
) -> np.ndarray:
    """Sparse GT depth (H, W) float32 in metres for the KITTI object layout; 0 = no measurement.

    The projection of `tests/data/README.md`: (u·w, v·w, w) = P2 · R0_rect · Tr_velo_to_cam · (x,y,z,1);
    keep w > `min_w` and the rounded (u, v) inside the image; depth = w (camera z); the nearest point wins
    where several fall on one pixel. `points` is a Velodyne scan (N, 4).
    """
    r0 = np.eye(4)
    r0[:3, :3] = calib.r0_rect
    tr = np.eye(4)
    tr[:3, :] = calib.tr_velo_to_cam
    xyz1 = points.astype(np.float64)
    xyz1[:, 3] = 1.0
    proj = (calib.p2 @ r0 @ tr @ xyz1.T).T  # (N, 3)
    w = proj[:, 2]
    front = w > min_w
    u = np.round(proj[front, 0] / w[front])
    v = np.round(proj[front, 1] / w[front])
    w = w[front]
    height, width = im_shape
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    rows, cols, w = v[inside].astype(np.int64), u[inside].astype(np.int64), w[inside]

    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (rows, cols), w)
    depth[np.isinf(depth)] = 0.0
    return depth.astype(np.float32)


@dataclass(frozen=True)
class EigenTestEntry:
    """One line of monodepth's `eigen_test_files.txt` (paths relative to the KITTI raw root)."""

    line_no: int  # 1-based line in the list file
    image: str  # e.g. 2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg
    date: str  # 2011_09_26: the folder holding calib_cam_to_cam.txt / calib_velo_to_cam.txt
    drive: str  # 2011_09_26_drive_0002_sync
    cam: int  # 2 (left) or 3, from image_0X
    frame: str  # 0000000069

    @property
    def velodyne(self) -> str:
        """The scan of this frame, relative to the KITTI raw root."""
        return f"{self.date}/{self.drive}/velodyne_points/data/{self.frame}.bin"

    @property
    def frame_id(self) -> str:
        """A name unique over the split: `<drive>_<frame>` (the prediction file is `<frame_id>.npy`)."""
        return f"{self.drive}_{self.frame}"


def parse_eigen_line(line: str, line_no: int, source: str | Path) -> EigenTestEntry:
    """Parse one non-blank list line (`left right`, only the left column is used; as monodepth's
    `read_file_data`: date = parts[0], drive = parts[1], camera = parts[2][-1], frame = parts[4][:10]).

    Raises `ValueError` naming `source:line_no` on a malformed line.
    """
    image = line.split()[0]
    parts = image.split("/")
    if len(parts) != 5 or not parts[2].startswith("image_0") or parts[2][-1] not in "23":
        raise ValueError(
            f"{source}:{line_no}: expected <date>/<drive>/image_0{{2,3}}/data/<frame>.<ext>, got {image!r}"
        )
    return EigenTestEntry(
        line_no=line_no,
        image=image,
        date=parts[0],
        drive=parts[1],
        cam=int(parts[2][-1]),
        frame=parts[4][:10],
    )


def read_eigen_test_list(path: str | Path) -> list[EigenTestEntry]:
    """All entries of an Eigen test list (blank lines skipped; line numbers are those of the file)."""
    with open(path, encoding="utf-8") as f:
        return [parse_eigen_line(line, n, path) for n, line in enumerate(f, start=1) if line.strip()]
