"""SGM proxy disparity labels (paper §4): 9×7 census, Hamming cost, 8-path SGM, WTA, sub-pixel, LR check.

Torch-free. Two matchers share one contract and one left-right check:

- ``"sgm"`` (default): the paper's generator, implemented here with numba. Census transform over a 9×7
  window (9 wide, 7 tall, 62 bits), Hamming matching cost, aggregation along 8 scanline paths with
  penalties P1 / P2 (P2 optionally intensity-adaptive), winner-takes-all, parabola sub-pixel refinement.
  The right-view map is read from the *same* aggregated cost volume by searching its diagonals
  (Hirschmüller 2008, §2.4: ``D_R(x) = argmin_d S(x + d, d)``), so no second aggregation is needed.
- ``"sgbm"``: OpenCV's ``StereoSGBM`` in 8-path mode (``MODE_HH``); the right map by flipping and swapping
  the pair.

Both then apply the left-right consistency check with ε = ``lr_max_diff_px`` (paper: ε = 1): a left pixel
``p`` is kept iff ``|D_L(p) − D_R(p − D_L(p))| ≤ ε`` and symmetrically for the right map. Invalid = 0.

Conventions: images are rectified, ``(H, W)`` gray or ``(H, W, C)`` RGB(A) (channel order RGB; alpha is
dropped), uint8 / uint16 / float in the 0..255 range (uint16 is scaled by 1/257). Disparities are in pixels
of the input resolution (``disp_px``), float32, left map: ``x_right = x_left − d``; right map:
``x_left = x_right + d``. ``0`` means invalid, so a true disparity of 0 px cannot be represented.
Candidate disparities are ``0 .. max_disp − 1``.

Implementation notes (speed): the 8 paths are split into two sweeps that run on two threads at once:
top-down (left-to-right horizontal + the 3 paths coming from the row above) and bottom-up (the 4
opposite paths). Each sweep stores its 4-path sum only for the half of the image it reaches first; when
it crosses into the other half it adds the other sweep's stored sums and does the WTA for that row
immediately. So only one 4-path sum per pixel is ever stored: one ``H × W × max_disp`` uint16 array
(179 MB for KITTI at 192 disparities, 805 MB for a 2048×1024 Cityscapes frame), reused across calls.
Costs, path terms and sums are 16-bit integers so that the per-disparity loops vectorize. The numba
kernels release the GIL and run on plain Python threads; they are compiled once and cached on disk
(``cache=True``), so only the first call in a fresh environment pays the compilation (see ``warm_up``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import numpy as np
from numba import njit

Matcher = Literal["sgm", "sgbm"]
MATCHERS: tuple[Matcher, ...] = ("sgm", "sgbm")

CENSUS_WIDTH = 9
CENSUS_HEIGHT = 7
#: Largest census Hamming cost: 9·7 window minus the centre pixel.
CENSUS_MAX_COST = CENSUS_WIDTH * CENSUS_HEIGHT - 1
#: Path term sentinel outside the disparity range (index −1 and max_disp); L + P1 must stay in int16.
_SENTINEL = 0x3FFF
#: P2 bound so that 8 path terms (each ≤ CENSUS_MAX_COST + P2) fit the uint16 sum.
_MAX_P2 = 65535 // 8 - CENSUS_MAX_COST


@dataclass(frozen=True)
class SGMConfig:
    """Settings of the proxy-label generator (both matchers).

    Attributes:
        matcher: ``"sgm"`` (census SGM, numba) or ``"sgbm"`` (OpenCV StereoSGBM, MODE_HH).
        max_disp: number of candidate disparities; candidates are ``0 .. max_disp − 1`` px.
        p1: SGM penalty for a ±1 px disparity change between path neighbours (census cost units, 0..62).
        p2: SGM penalty for a larger change (census cost units), ``p1 ≤ p2 ≤ 8129``.
        p2_gamma: intensity adaptation of P2: ``P2' = max(P1, P2 / (1 + |ΔI| / p2_gamma))`` with ``ΔI`` the
            gray-level difference (0..255) between path neighbours; ``0`` keeps P2 constant.
        lr_max_diff_px: ε of the left-right consistency check (px); paper: 1.
        speckle_max_size: after the LR check, connected regions of at most this many pixels whose
            neighbouring disparities differ by ≤ ``speckle_max_diff_px`` are invalidated (OpenCV
            ``filterSpeckles``); ``0`` disables it.
        speckle_max_diff_px: disparity step (px) that separates speckle regions.
        sgbm_block_size: StereoSGBM block size (odd); its P1 / P2 are ``8·C·b²`` and ``32·C·b²`` (C channels).
        sgbm_uniqueness_ratio: StereoSGBM uniqueness ratio (percent margin), ``0`` disables it.
        sgbm_speckle_window: StereoSGBM's internal speckle filter window (left map only); ``0`` disables it.
        sgbm_speckle_range: StereoSGBM's internal speckle range (in its 1/16 px units divided by 16).
        threads: threads for the census SGM (its two sweeps run concurrently); does not change the result.
    """

    matcher: Matcher = "sgm"
    max_disp: int = 192
    p1: int = 8
    p2: int = 100
    p2_gamma: float = 0.0
    lr_max_diff_px: float = 1.0
    speckle_max_size: int = 100
    speckle_max_diff_px: float = 1.0
    sgbm_block_size: int = 5
    sgbm_uniqueness_ratio: int = 10
    sgbm_speckle_window: int = 100
    sgbm_speckle_range: int = 2
    threads: int = 2

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {MATCHERS}, got {self.matcher!r}")
        if not 2 <= self.max_disp <= 65535:
            raise ValueError(f"max_disp must be in 2..65535, got {self.max_disp}")
        if not 0 <= self.p1 <= self.p2 <= _MAX_P2:
            raise ValueError(f"need 0 <= p1 <= p2 <= {_MAX_P2}, got p1={self.p1}, p2={self.p2}")
        if self.p2_gamma < 0:
            raise ValueError(f"p2_gamma must be >= 0, got {self.p2_gamma}")
        if self.lr_max_diff_px < 0:
            raise ValueError(f"lr_max_diff_px must be >= 0, got {self.lr_max_diff_px}")
        if self.speckle_max_size < 0 or self.speckle_max_diff_px < 0:
            raise ValueError("speckle_max_size and speckle_max_diff_px must be >= 0")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.sgbm_block_size < 1 or self.sgbm_block_size % 2 == 0:
            raise ValueError(f"sgbm_block_size must be odd and >= 1, got {self.sgbm_block_size}")


# ----------------------------------------------------------------------------------------------------------
# numba kernels
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _census_kernel(gray_pad: np.ndarray, height: int, width: int) -> np.ndarray:
    """Census bits of every pixel; ``gray_pad`` is the image edge-padded by 3 rows and 4 columns."""
    out = np.zeros((height, width), np.uint64)
    ry = CENSUS_HEIGHT // 2
    rx = CENSUS_WIDTH // 2
    one = np.uint64(1)
    for y in range(height):
        bits = out[y]
        centre = gray_pad[y + ry, rx : rx + width]
        for dy in range(-ry, ry + 1):
            for dx in range(-rx, rx + 1):
                if dy == 0 and dx == 0:
                    continue
                nb = gray_pad[y + ry + dy, rx + dx : rx + dx + width]
                for x in range(width):
                    bits[x] = (bits[x] << one) | np.uint64(nb[x] < centre[x])
    return out


@njit(cache=True)
def _popcount64(v: np.uint64) -> np.uint64:
    # SWAR popcount; LLVM turns this idiom into (v)popcnt.
    v = v - ((v >> np.uint64(1)) & np.uint64(0x5555555555555555))
    v = (v & np.uint64(0x3333333333333333)) + ((v >> np.uint64(2)) & np.uint64(0x3333333333333333))
    v = (v + (v >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (v * np.uint64(0x0101010101010101)) >> np.uint64(56)


@njit(cache=True)
def _path_step(
    cost: np.ndarray,
    lbuf: np.ndarray,
    lmin: np.ndarray,
    k: int,
    src_par: int,
    src_col: int,
    dst_par: int,
    dst_col: int,
    p1: np.int16,
    p2: np.int16,
    acc: np.ndarray,
    first: bool,
) -> None:
    """One SGM recursion along path ``k``: ``L(p,d) = C(p,d) + min(L(p−r,d), L(p−r,d±1) + P1,
    min_i L(p−r,i) + P2) − min_i L(p−r,i)``.

    ``lbuf[par, k, col]`` holds the path term of one (padded) column with sentinels at disparity index 0
    and ``max_disp + 1``; ``lmin[par, k, col]`` its minimum. Reads ``p − r`` at (``src_par``, ``src_col``),
    writes ``p`` at (``dst_par``, ``dst_col``) and adds the new term to ``acc`` (stores it if ``first``).
    Indexing the buffers directly (no array views) keeps numba from reference counting in this hot loop.
    """
    n = cost.shape[0]
    prev_min = lmin[src_par, k, src_col]
    jump = np.int16(prev_min + p2)
    new_min = np.int16(_SENTINEL)
    for d in range(n):
        best = min(
            min(lbuf[src_par, k, src_col, d + 1], jump),
            np.int16(min(lbuf[src_par, k, src_col, d], lbuf[src_par, k, src_col, d + 2]) + p1),
        )
        v = np.int16(np.int16(cost[d] + best) - prev_min)
        lbuf[dst_par, k, dst_col, d + 1] = v
        if first:
            acc[d] = v
        else:
            acc[d] = np.int16(acc[d] + v)
        new_min = min(new_min, v)
    lmin[dst_par, k, dst_col] = new_min


@njit(cache=True)
def _penalty2(a: float, b: float, p1: int, p2: int, gamma: float) -> np.int16:
    """P2, optionally adapted to the gray-level step ``|a − b|`` between path neighbours."""
    if gamma <= 0.0:
        return np.int16(p2)
    return np.int16(max(p1, int(p2 / (1.0 + abs(a - b) / gamma))))


@njit(cache=True)
def _parabola(bi: np.int64, c_minus: np.int32, c_best: np.int32, c_plus: np.int32) -> np.float32:
    """Sub-pixel minimum of the parabola through the costs at ``bi − 1, bi, bi + 1``."""
    den = c_minus - 2 * c_best + c_plus
    if den <= 0:
        return np.float32(bi)
    return np.float32(bi + (c_minus - c_plus) / (2.0 * den))


@njit(cache=True)
def _decide_right_row(tot: np.ndarray, rkey: np.ndarray, y: int, disp_r: np.ndarray) -> None:
    """Phase 1, after a row's left decisions: the right WTA + sub-pixel disparities of row ``y`` from the
    keys gathered along the diagonals (``rkey`` is indexed by reversed right column)."""
    width, nd = tot.shape
    for xr in range(width):
        bi = np.int64(rkey[width - 1 - xr] & np.uint32(0xFFFF))
        if 0 < bi < min(nd, width - xr) - 1:
            disp_r[y, xr] = _parabola(
                bi,
                np.int32(tot[xr + bi - 1, bi - 1]),
                np.int32(tot[xr + bi, bi]),
                np.int32(tot[xr + bi + 1, bi + 1]),
            )
        else:
            disp_r[y, xr] = np.float32(bi)


@njit(cache=True, nogil=True)
def _sweep(
    task: int,
    phase: int,
    census_l: np.ndarray,
    census_r_rev: np.ndarray,
    gray_pad: np.ndarray,
    p1_: int,
    p2: int,
    gamma: float,
    s_half: np.ndarray,
    lbuf: np.ndarray,
    lmin: np.ndarray,
    disp_l: np.ndarray,
    disp_r: np.ndarray,
) -> None:
    """Half of a sweep: task 0 = top-down paths, task 1 = bottom-up paths; phase 0 stores, phase 1 decides.

    Paths: 0, 1, 2 arrive from the previous row at columns x+1, x, x−1; 3 is horizontal (left-to-right in
    task 0, right-to-left in task 1). Phase 0 covers the first half of the sweep's rows and stores its
    4-path sums in ``s_half``; phase 1 covers the other half, adds the opposite sweep's stored sums and
    writes the WTA + sub-pixel disparities of those rows into ``disp_l`` and ``disp_r``.
    ``lbuf``/``lmin`` (parity, path, padded column, ...) carry the path state from phase 0 to phase 1.
    """
    height, width = census_l.shape
    nd = lbuf.shape[3] - 2
    p1 = np.int16(p1_)
    fill = np.int16(CENSUS_MAX_COST)
    n_first = height // 2 if task == 0 else height - height // 2
    row_lo, row_hi = (0, n_first) if phase == 0 else (n_first, height)
    cost = np.empty(nd, np.int16)
    acc = np.empty(nd, np.int16)
    tot = np.empty((width, nd), np.uint16)
    rkey = np.empty(width, np.uint32)
    idx = np.arange(nd).astype(np.uint32)
    shift = np.uint32(16)
    for yi in range(row_lo, row_hi):
        y = yi if task == 0 else height - 1 - yi
        y_prev = y - 1 if task == 0 else y + 1
        src = yi % 2
        dst = 1 - src
        rkey[:] = 0xFFFFFFFF
        for xi in range(width):
            x = xi if task == 0 else width - 1 - xi
            x_prev = x - 1 if task == 0 else x + 1
            # Hamming costs; candidates with d > x have no match in the right image: maximal cost.
            n_valid = min(nd, x + 1)
            c0 = census_l[y, x]
            # unsigned column index: numba then emits no negative-index wraparound and the loop vectorizes
            base = np.uint64(width - 1 - x)
            for d in range(n_valid):
                cost[d] = np.int16(_popcount64(c0 ^ census_r_rev[y, base + np.uint64(d)]))
            for d in range(nd - n_valid):
                cost[n_valid + d] = fill
            g = gray_pad[y + 1, x + 1]
            for k in range(3):
                xs = x + 1 - k
                p2e = _penalty2(g, gray_pad[y_prev + 1, xs + 1], p1_, p2, gamma)
                _path_step(cost, lbuf, lmin, k, src, xs + 1, dst, x + 1, p1, p2e, acc, k == 0)
            # horizontal: the previous pixel of this row is already in the destination parity
            p2e = _penalty2(g, gray_pad[y + 1, x_prev + 1], p1_, p2, gamma)
            _path_step(cost, lbuf, lmin, 3, dst, x_prev + 1, dst, x + 1, p1, p2e, acc, False)
            if phase == 0:
                for d in range(nd):
                    s_half[y, x, d] = np.uint16(acc[d])
                continue
            # phase 1: total cost of all 8 paths; left WTA on this pixel, right WTA along its diagonal.
            # Keys pack (cost << 16 | d) so that one min gives the best disparity, ties to the smaller d.
            for d in range(nd):
                tot[x, d] = np.uint16(np.uint16(acc[d]) + s_half[y, x, d])
            key = np.uint32(0xFFFFFFFF)
            for d in range(n_valid):
                kd = np.uint32((np.uint32(tot[x, d]) << shift) | idx[d])
                key = min(key, kd)
                j = base + np.uint64(d)
                rkey[j] = min(rkey[j], kd)
            bi = np.int64(key & np.uint32(0xFFFF))
            if 0 < bi < n_valid - 1:
                disp_l[y, x] = _parabola(
                    bi, np.int32(tot[x, bi - 1]), np.int32(tot[x, bi]), np.int32(tot[x, bi + 1])
                )
            else:
                disp_l[y, x] = np.float32(bi)
        if phase == 1:
            _decide_right_row(tot, rkey, y, disp_r)


@njit(cache=True, nogil=True)
def _lr_check_kernel(
    disp_l: np.ndarray, disp_r: np.ndarray, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    height, width = disp_l.shape
    out_l = np.zeros_like(disp_l)
    out_r = np.zeros_like(disp_r)
    for y in range(height):
        for x in range(width):
            d = disp_l[y, x]
            if d > 0:
                xr = int(np.floor(x - d + 0.5))
                if 0 <= xr < width and abs(d - disp_r[y, xr]) <= max_diff:
                    out_l[y, x] = d
            d = disp_r[y, x]
            if d > 0:
                xl = int(np.floor(x + d + 0.5))
                if 0 <= xl < width and abs(d - disp_l[y, xl]) <= max_diff:
                    out_r[y, x] = d
    return out_l, out_r


# ----------------------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------------------


def to_gray(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` or ``(H, W, C)`` RGB(A) image → float32 ``(H, W)`` gray in 0..255 (BT.601 luma).

    uint16 input is scaled by 1/257; float input is taken as already in 0..255.
    """
    img = np.asarray(image)
    scale = np.float32(1.0 / 257.0 if img.dtype == np.uint16 else 1.0)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        elif img.shape[2] in (3, 4):
            # element-wise (not a matmul, whose BLAS kernels may round equal pixels differently)
            rgb = img[..., :3].astype(np.float32)
            img = (
                rgb[..., 0] * np.float32(0.299)
                + rgb[..., 1] * np.float32(0.587)
                + rgb[..., 2] * np.float32(0.114)
            )
        else:
            raise ValueError(f"expected 1, 3 or 4 channels, got shape {img.shape}")
    elif img.ndim != 2:
        raise ValueError(f"expected a (H, W) or (H, W, C) image, got shape {img.shape}")
    return np.ascontiguousarray(img, dtype=np.float32) * scale


def census_transform(gray: np.ndarray) -> np.ndarray:
    """9×7 census transform (9 wide, 7 tall) of a ``(H, W)`` image → uint64 ``(H, W)``.

    Bit ``k`` (row-major over the window without its centre, most significant first) is 1 where that
    neighbour is darker than the centre. Borders are edge-replicated.
    """
    g = np.asarray(gray, dtype=np.float32)
    if g.ndim != 2:
        raise ValueError(f"census_transform expects a (H, W) image, got shape {g.shape}")
    pad = np.pad(g, ((CENSUS_HEIGHT // 2,) * 2, (CENSUS_WIDTH // 2,) * 2), mode="edge")
    return _census_kernel(pad, g.shape[0], g.shape[1])


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in shape: {left.shape} vs {right.shape}")
    if left.ndim not in (2, 3) or left.shape[0] < 1 or left.shape[1] < 1:
        raise ValueError(f"expected (H, W) or (H, W, C) images, got shape {left.shape}")


_SCRATCH = threading.local()


def _scratch_volume(height: int, width: int, max_disp: int) -> np.ndarray:
    """An uninitialised uint16 ``(H, W, max_disp)`` array, reused by later calls of this thread.

    A fresh allocation of that size (179 MB for KITTI at 192 disparities) pays its page faults again on
    every pair; keeping the last one per thread avoids that in dataset runs (the memory stays allocated
    until the thread ends).
    """
    shape = (height, width, max_disp)
    buf = getattr(_SCRATCH, "volume", None)
    if buf is None or buf.shape != shape:
        _SCRATCH.volume = None  # free the old one before allocating the new one
        buf = np.empty(shape, np.uint16)
        _SCRATCH.volume = buf
    return buf


def _run_tasks(tasks: list[Callable[[], object]], threads: int) -> list[object]:
    """Run the callables on up to ``threads`` threads (the numba kernels release the GIL); keep order."""
    if threads <= 1 or len(tasks) == 1:
        return [task() for task in tasks]
    with ThreadPoolExecutor(max_workers=min(threads, len(tasks))) as pool:
        futures = [pool.submit(task) for task in tasks]
        return [f.result() for f in futures]


def sgm_raw_disparities(
    left: np.ndarray, right: np.ndarray, config: SGMConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Census SGM before the LR check: WTA + parabola sub-pixel maps for both views.

    Returns ``(disp_left_px, disp_right_px)``, float32 ``(H, W)`` in ``[0, max_disp − 1]``; every pixel gets
    a value (no invalidation yet). Uses ``max_disp``, ``p1``, ``p2``, ``p2_gamma`` and ``threads``.
    """
    _check_pair(left, right)
    gray_l = to_gray(left)
    gray_r = to_gray(right)
    census_l, census_r = (
        np.asarray(c)
        for c in _run_tasks(
            [partial(census_transform, gray_l), partial(census_transform, gray_r)], config.threads
        )
    )
    census_r_rev = np.ascontiguousarray(census_r[:, ::-1])
    gray_pad = np.pad(gray_l, 1, mode="edge")
    height, width = gray_l.shape
    nd = config.max_disp
    s_half = _scratch_volume(height, width, nd)
    # per sweep: (parity, path, padded column, padded disparity); zero border columns make a path that
    # enters the image start with L = C; sentinels bound the disparity range.
    lbuf = np.zeros((2, 2, 4, width + 2, nd + 2), np.int16)
    lbuf[..., 0] = _SENTINEL
    lbuf[..., nd + 1] = _SENTINEL
    lmin = np.zeros((2, 2, 4, width + 2), np.int16)
    disp_l = np.zeros((height, width), np.float32)
    disp_r = np.zeros((height, width), np.float32)
    gamma = float(config.p2_gamma)
    for phase in (0, 1):  # phase 1 of one sweep reads what phase 0 of the other stored
        sweeps: list[Callable[[], object]] = [
            partial(
                _sweep,
                task,
                phase,
                census_l,
                census_r_rev,
                gray_pad,
                config.p1,
                config.p2,
                gamma,
                s_half,
                lbuf[task],
                lmin[task],
                disp_l,
                disp_r,
            )
            for task in (0, 1)
        ]
        _run_tasks(sweeps, config.threads)
    return disp_l, disp_r


def make_sgbm_matcher(config: SGMConfig, channels: int) -> Any:
    """OpenCV ``StereoSGBM`` in 8-path mode (``MODE_HH``) for ``config`` and ``channels``-channel input.

    ``numDisparities`` = ``max_disp`` rounded up to a multiple of 16; P1 / P2 = ``8·C·b²`` / ``32·C·b²``;
    OpenCV's own left-right check is off (``disp12MaxDiff = −1``) because ours runs afterwards.
    """
    import cv2  # OpenCV only for this matcher and the speckle filter

    b = config.sgbm_block_size
    return cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=-(-config.max_disp // 16) * 16,
        blockSize=b,
        P1=8 * channels * b * b,
        P2=32 * channels * b * b,
        disp12MaxDiff=-1,
        uniquenessRatio=config.sgbm_uniqueness_ratio,
        speckleWindowSize=config.sgbm_speckle_window,
        speckleRange=config.sgbm_speckle_range,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )


def sgbm_raw_disparities(
    left: np.ndarray, right: np.ndarray, config: SGMConfig
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV StereoSGBM (MODE_HH, 8 paths) for both views, before our LR check.

    SGBM leaves its first ``numDisparities`` columns empty, so both images are edge-padded on the left by
    that many columns (and on the right by half a block, which tiny images need) and the result is cropped
    back; the right map is computed by flipping both images horizontally and swapping them. Returns
    float32 ``(H, W)`` maps in px, 0 where SGBM gives no value.
    """
    _check_pair(left, right)
    img_l = _to_sgbm_input(left)
    img_r = _to_sgbm_input(right)
    matcher = make_sgbm_matcher(config, 1 if img_l.ndim == 2 else img_l.shape[2])
    pad = int(matcher.getNumDisparities())
    tail = config.sgbm_block_size // 2 + 1  # SGBM also needs width > numDisparities + blockSize / 2
    width = img_l.shape[1]

    def run(ref: np.ndarray, other: np.ndarray) -> np.ndarray:
        widths = ((0, 0), (pad, tail)) + (((0, 0),) if ref.ndim == 3 else ())
        raw = matcher.compute(np.pad(ref, widths, mode="edge"), np.pad(other, widths, mode="edge"))
        return np.where(raw > 0, raw.astype(np.float32) / np.float32(16.0), np.float32(0.0))[
            :, pad : pad + width
        ]

    disp_l = run(img_l, img_r)
    disp_r = run(np.ascontiguousarray(img_r[:, ::-1]), np.ascontiguousarray(img_l[:, ::-1]))[:, ::-1]
    return np.ascontiguousarray(disp_l, np.float32), np.ascontiguousarray(disp_r, np.float32)


def _to_sgbm_input(image: np.ndarray) -> np.ndarray:
    """uint8 gray or 3-channel image for OpenCV (channel order does not matter to SGBM)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.dtype == np.uint16:
        img = img.astype(np.float32) / np.float32(257.0)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img), 0, 255)
    return np.ascontiguousarray(img, dtype=np.uint8)


def left_right_check(
    disp_left_px: np.ndarray, disp_right_px: np.ndarray, max_diff_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Left-right consistency check (paper §4, ε = ``max_diff_px``), both views; invalid = 0.

    A left pixel ``(y, x)`` with ``d = D_L(y, x) > 0`` survives iff ``x_r = round(x − d)`` is inside the
    image and ``|d − D_R(y, x_r)| ≤ ε``; a right pixel with ``d = D_R(y, x) > 0`` iff ``x_l = round(x + d)``
    is inside and ``|d − D_L(y, x_l)| ≤ ε``. Inputs are not modified.
    """
    dl = np.ascontiguousarray(disp_left_px, dtype=np.float32)
    dr = np.ascontiguousarray(disp_right_px, dtype=np.float32)
    if dl.shape != dr.shape or dl.ndim != 2:
        raise ValueError(f"expected two (H, W) maps of one shape, got {dl.shape} and {dr.shape}")
    return _lr_check_kernel(dl, dr, float(max_diff_px))


def remove_speckles(disp_px: np.ndarray, max_size: int, max_diff_px: float) -> np.ndarray:
    """Invalidate (set to 0) connected regions of ≤ ``max_size`` pixels (OpenCV ``filterSpeckles``).

    Neighbouring pixels belong to one region when their disparities differ by ≤ ``max_diff_px``; invalid
    pixels (0) never join a region. Works at 1/16 px resolution (disparities above 2047 px are grouped
    as 2047 px). Returns a new float32 map.
    """
    import cv2

    fixed = np.clip(np.round(np.asarray(disp_px, dtype=np.float32) * 16.0), 0, 32767).astype(np.int16)
    cv2.filterSpeckles(fixed, 0, int(max_size), round(max_diff_px * 16.0))
    return np.where(fixed > 0, disp_px, 0.0).astype(np.float32)


def compute_disparity_pair(
    left: np.ndarray, right: np.ndarray, config: SGMConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Proxy disparities for a rectified pair: matcher, LR check (ε = ``config.lr_max_diff_px``), speckles.

    Args:
        left, right: rectified images of one shape, ``(H, W)`` or ``(H, W, C)`` RGB(A), any width.
        config: generator settings; default ``SGMConfig()`` (census SGM, 192 disparities).

    Returns:
        ``(disp_left_px, disp_right_px)``: float32 ``(H, W)`` disparities in px of the input resolution,
        0 = invalid (failed the LR check, removed as a speckle, or no estimate).
    """
    cfg = config if config is not None else SGMConfig()
    if cfg.matcher == "sgm":
        raw_l, raw_r = sgm_raw_disparities(left, right, cfg)
    else:
        raw_l, raw_r = sgbm_raw_disparities(left, right, cfg)
    disp_l, disp_r = left_right_check(raw_l, raw_r, cfg.lr_max_diff_px)
    if cfg.speckle_max_size > 0:
        disp_l = remove_speckles(disp_l, cfg.speckle_max_size, cfg.speckle_max_diff_px)
        disp_r = remove_speckles(disp_r, cfg.speckle_max_size, cfg.speckle_max_diff_px)
    return disp_l, disp_r


def warm_up(config: SGMConfig | None = None) -> None:
    """Compile (or load from the on-disk cache) the numba kernels by matching a tiny synthetic pair.

    Call it once before timing, or in a parent process before starting workers so that they all load
    the cache instead of compiling at the same time. Has no other effect.
    """
    cfg = config if config is not None else SGMConfig()
    tex = np.random.default_rng(0).integers(0, 256, (8, 40), dtype=np.uint8)
    compute_disparity_pair(tex[:, 4:36], tex[:, :32], SGMConfig(max_disp=8, threads=1, matcher=cfg.matcher))
