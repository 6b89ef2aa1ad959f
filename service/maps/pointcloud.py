"""Point clouds: a disparity map and its image -> coloured 3-D points in the camera frame, as binary PLY.

Camera frame of OpenCV (x right, y down, z forward), metres. For the pixel in column u and row v (integer indices,
the centre of the top-left pixel is (0, 0)) with disparity d > 0 in pixels of the input image:

    z = fx * baseline / d,    x = (u - cx) * z / fx,    y = (v - cy) * z / fy

with the model's training baseline (a monocular network predicts the disparity of the stereo rig it was trained
on). Pixels with d <= 0 (or not finite) and points with z > max_depth are left out. Why a point cloud at all:
it is the form a 3-D viewer (or a robot) takes the depth in, and it carries the colour along.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.params import FOCAL_PX, MAX_DEPTH_M, PRINCIPAL_POINT_PX

#: One vertex as written: float x, y, z then uchar red, green, blue, little-endian, no padding.
PLY_VERTEX_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
#: An upper bound of the header's bytes (it is about 200).
PLY_HEADER_MAX_BYTES = 512
#: The farthest point kept when the client gives no max_depth (metres): KITTI's usual evaluation cap.
DEFAULT_MAX_DEPTH_M = 80.0
PLY_MEDIA_TYPE = "application/x-ply"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels of the input image."""

    fx: float
    fy: float
    cx: float
    cy: float


def resolve_intrinsics(
    width: int,
    height: int,
    default_focal_px: float,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
) -> Intrinsics:
    """The given values, the missing ones defaulted: fx = `default_focal_px`, fy = fx (square pixels),
    cx = width / 2, cy = height / 2."""
    fx_px = default_focal_px if fx is None else fx
    return Intrinsics(
        fx=fx_px,
        fy=fx_px if fy is None else fy,
        cx=width / 2 if cx is None else cx,
        cy=height / 2 if cy is None else cy,
    )


def max_ply_bytes(height: int, width: int) -> int:
    """The largest PLY an (H, W) image can give: every pixel a vertex."""
    return PLY_HEADER_MAX_BYTES + PLY_VERTEX_DTYPE.itemsize * height * width


def point_cloud(
    disp_px: np.ndarray, image_rgb: np.ndarray, intrinsics: Intrinsics, baseline_m: float, max_depth_m: float
) -> np.ndarray:
    """(H, W) disparity in pixels and the (H, W, 3) uint8 image -> (N,) `PLY_VERTEX_DTYPE` vertices, row-major
    order of the pixels kept (module docstring). ValueError if the shapes disagree."""
    if disp_px.ndim != 2 or image_rgb.shape != (*disp_px.shape, 3):
        raise ValueError(f"disparity {disp_px.shape} and image {image_rgb.shape} do not match")
    disp = np.asarray(disp_px, dtype=np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.zeros_like(disp)
    with np.errstate(over="ignore"):  # an overflowing depth is inf, past any max_depth: left out
        np.divide(np.float32(intrinsics.fx * baseline_m), disp, out=depth, where=valid)
    keep = valid & (depth <= max_depth_m)
    rows, cols = np.nonzero(keep)
    z = depth[keep]
    vertices = np.empty(z.size, dtype=PLY_VERTEX_DTYPE)
    vertices["x"] = (cols.astype(np.float32) - np.float32(intrinsics.cx)) * z / np.float32(intrinsics.fx)
    vertices["y"] = (rows.astype(np.float32) - np.float32(intrinsics.cy)) * z / np.float32(intrinsics.fy)
    vertices["z"] = z
    colours = image_rgb[keep]
    vertices["red"], vertices["green"], vertices["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    return vertices


def ply_header(count: int, intrinsics: Intrinsics, baseline_m: float) -> bytes:
    """The ASCII header of a binary little-endian PLY of `count` `PLY_VERTEX_DTYPE` vertices."""
    lines = [
        "ply",
        "format binary_little_endian 1.0",
        "comment monoResMatch point cloud: metres, camera frame x right, y down, z forward",
        f"comment fx {intrinsics.fx:.9g} fy {intrinsics.fy:.9g} cx {intrinsics.cx:.9g} cy {intrinsics.cy:.9g}"
        f" baseline_m {baseline_m:.9g}",
        f"element vertex {count}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "end_header",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def encode_ply(vertices: np.ndarray, intrinsics: Intrinsics, baseline_m: float) -> bytes:
    """The vertices as a binary little-endian PLY file (header + packed records)."""
    return ply_header(len(vertices), intrinsics, baseline_m) + vertices.astype(PLY_VERTEX_DTYPE).tobytes()


def check_camera(intrinsics: Intrinsics, max_depth_m: float) -> None:
    """ValueError (one line) unless fx, fy, cx, cy and max_depth are inside their `service.params` ranges."""
    for name, value in (("fx", intrinsics.fx), ("fy", intrinsics.fy)):
        FOCAL_PX.check(name, value)
    for name, value in (("cx", intrinsics.cx), ("cy", intrinsics.cy)):
        PRINCIPAL_POINT_PX.check(name, value)
    MAX_DEPTH_M.check("max_depth", max_depth_m)
