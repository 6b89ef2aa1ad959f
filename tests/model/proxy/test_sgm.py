"""Census SGM proxy labels (model/proxy/sgm.py): against a plain numpy reference, synthetic pairs and KITTI."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.sgm import load_pairs, score
from model.proxy.sgm import (
    CENSUS_MAX_COST,
    SGMConfig,
    census_transform,
    compute_disparity_pair,
    left_right_check,
    sgm_raw_disparities,
    to_gray,
)
from tests.conftest import DATA

# ------------------------------------------------------------------------------------------------------
# numpy reference (slow, straightforward)
# ------------------------------------------------------------------------------------------------------


def ref_census(gray: np.ndarray) -> np.ndarray:
    h, w = gray.shape
    pad = np.pad(gray.astype(np.float32), ((3, 3), (4, 4)), mode="edge")
    centre = pad[3 : 3 + h, 4 : 4 + w]
    bits = np.zeros((h, w), np.uint64)
    for dy in range(-3, 4):
        for dx in range(-4, 5):
            if dy == 0 and dx == 0:
                continue
            nb = pad[3 + dy : 3 + dy + h, 4 + dx : 4 + dx + w]
            bits = (bits << np.uint64(1)) | (nb < centre).astype(np.uint64)
    return bits


def popcount(v: np.ndarray) -> np.ndarray:
    as_bytes = np.ascontiguousarray(v, dtype=np.uint64).view(np.uint8).reshape(*v.shape, 8)
    return np.unpackbits(as_bytes, axis=-1).sum(axis=-1)


def ref_cost_volume(gl: np.ndarray, gr: np.ndarray, nd: int) -> np.ndarray:
    cl, cr = ref_census(gl), ref_census(gr)
    h, w = gl.shape
    cost = np.full((h, w, nd), CENSUS_MAX_COST, np.int64)
    for d in range(min(nd, w)):
        cost[:, d:, d] = popcount(cl[:, d:] ^ cr[:, : w - d])
    return cost


def ref_aggregate(cost: np.ndarray, gray: np.ndarray, p1: int, p2: int, gamma: float) -> np.ndarray:
    h, w, nd = cost.shape
    total = np.zeros_like(cost)
    for dy, dx in [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]:
        lr = np.zeros_like(cost)
        ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
        xs = list(range(w)) if dx >= 0 else list(range(w - 1, -1, -1))
        for y in ys:
            for x in xs:
                py, px = y - dy, x - dx
                if not (0 <= py < h and 0 <= px < w):
                    lr[y, x] = cost[y, x]
                    continue
                prev = lr[py, px]
                pen2 = p2
                if gamma > 0:
                    diff = float(abs(np.float32(gray[y, x]) - np.float32(gray[py, px])))
                    pen2 = max(p1, int(p2 / (1.0 + diff / gamma)))
                up = np.concatenate([[10**9], prev[:-1]])
                down = np.concatenate([prev[1:], [10**9]])
                best = np.minimum.reduce([prev, up + p1, down + p1, np.full(nd, prev.min() + pen2)])
                lr[y, x] = cost[y, x] + best - prev.min()
        total += lr
    return total


def parabola(bi: int, a: float, b: float, c: float) -> float:
    den = a - 2 * b + c
    return float(bi) if den <= 0 else bi + (a - c) / (2.0 * den)


def ref_wta(total: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w, nd = total.shape
    dl = np.zeros((h, w), np.float64)
    dr = np.zeros((h, w), np.float64)
    for y in range(h):
        for x in range(w):
            n = min(nd, x + 1)
            c = total[y, x, :n]
            bi = int(np.argmin(c))
            dl[y, x] = parabola(bi, c[bi - 1], c[bi], c[bi + 1]) if 0 < bi < n - 1 else bi
            n = min(nd, w - x)
            c = np.array([total[y, x + d, d] for d in range(n)])
            bi = int(np.argmin(c))
            dr[y, x] = parabola(bi, c[bi - 1], c[bi], c[bi + 1]) if 0 < bi < n - 1 else bi
    return dl, dr


def ref_lr_check(dl: np.ndarray, dr: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    h, w = dl.shape
    out_l, out_r = np.zeros_like(dl), np.zeros_like(dr)
    for y in range(h):
        for x in range(w):
            d = dl[y, x]
            xr = int(np.floor(x - d + 0.5))
            if d > 0 and 0 <= xr < w and abs(d - dr[y, xr]) <= eps:
                out_l[y, x] = d
            d = dr[y, x]
            xl = int(np.floor(x + d + 0.5))
            if d > 0 and 0 <= xl < w and abs(d - dl[y, xl]) <= eps:
                out_r[y, x] = d
    return out_l, out_r


# ------------------------------------------------------------------------------------------------------
# synthetic scenes
# ------------------------------------------------------------------------------------------------------


def shifted_texture(h: int, w: int, disp: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """left(x) = T(x), right(x) = T(x + disp): every left pixel has disparity ``disp``."""
    tex = np.random.default_rng(seed).integers(0, 256, (h, w + disp)).astype(np.uint8)
    return np.ascontiguousarray(tex[:, :w]), np.ascontiguousarray(tex[:, disp : disp + w])


def layered_scene(h: int = 64, w: int = 160) -> tuple[np.ndarray, np.ndarray, dict[str, object]]:
    """Background at 4 px, a square at 20 px; the 16 px band left of the square is occluded in the right view."""
    rng = np.random.default_rng(1)
    d_bg, d_fg = 4, 20
    x0, x1, y0, y1 = 70, 120, 16, 48
    bg = rng.integers(0, 256, (h, w + 64)).astype(np.uint8)
    fg = rng.integers(0, 256, (h, w + 64)).astype(np.uint8)
    left = bg[:, :w].copy()
    left[y0:y1, x0:x1] = fg[y0:y1, x0:x1]
    right = bg[:, d_bg : d_bg + w].copy()  # right(x) = left(x + d)
    right[y0:y1, x0 - d_fg : x1 - d_fg] = fg[y0:y1, x0:x1]
    occluded = np.zeros((h, w), bool)
    occluded[y0:y1, x0 - (d_fg - d_bg) : x0] = True
    truth = np.full((h, w), float(d_bg))
    truth[y0:y1, x0:x1] = d_fg
    return left, right, {"occluded": occluded, "truth": truth}


# ------------------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------------------


def test_census_matches_reference() -> None:
    gray = np.random.default_rng(2).integers(0, 256, (13, 29)).astype(np.float32)
    gray[4:8, 5:9] = 100.0  # flat patch: equal neighbours give 0 bits
    np.testing.assert_array_equal(census_transform(gray), ref_census(gray))


@pytest.mark.parametrize(("h", "w", "nd", "gamma"), [(9, 23, 7, 0.0), (11, 17, 24, 0.0), (8, 21, 6, 15.0)])
def test_raw_sgm_matches_numpy_reference(h: int, w: int, nd: int, gamma: float) -> None:
    rng = np.random.default_rng(h * w)
    base = rng.integers(0, 256, (h, w + 3)).astype(np.uint8)
    left = base[:, :w]
    right = np.clip(base[:, 3 : w + 3].astype(int) + rng.integers(-20, 21, (h, w)), 0, 255).astype(np.uint8)
    cfg = SGMConfig(max_disp=nd, p1=7, p2=60, p2_gamma=gamma)
    dl, dr = sgm_raw_disparities(left, right, cfg)
    gl, gr = to_gray(left), to_gray(right)
    total = ref_aggregate(ref_cost_volume(gl, gr, nd), gl, cfg.p1, cfg.p2, gamma)
    ref_l, ref_r = ref_wta(total)
    np.testing.assert_allclose(dl, ref_l, atol=1e-5)
    np.testing.assert_allclose(dr, ref_r, atol=1e-5)


def test_left_right_check_matches_reference() -> None:
    rng = np.random.default_rng(3)
    truth = np.broadcast_to(rng.uniform(2, 10, (20, 1)), (20, 40))  # one disparity per row
    dl = (truth + rng.normal(0, 0.8, truth.shape)).clip(0).astype(np.float32)
    dr = (truth + rng.normal(0, 0.8, truth.shape)).clip(0).astype(np.float32)
    dl[0, :5] = 0.0  # already invalid stays invalid
    out_l, out_r = left_right_check(dl, dr, 1.0)
    ref_l, ref_r = ref_lr_check(dl, dr, 1.0)
    np.testing.assert_array_equal(out_l, ref_l)
    np.testing.assert_array_equal(out_r, ref_r)
    assert 0.2 < (out_l > 0).mean() < 0.95  # the check both keeps and rejects pixels here


def test_shifted_texture_recovers_known_disparity() -> None:
    disp = 9
    left, right = shifted_texture(60, 160, disp)
    dl, dr = compute_disparity_pair(left, right, SGMConfig(max_disp=32))
    inner = (slice(3, -3), slice(disp + 4, -4))  # away from the census border and the unmatched left band
    valid = dl[inner] > 0
    assert valid.mean() > 0.97
    assert np.abs(dl[inner][valid] - disp).max() < 0.5
    inner_r = (slice(3, -3), slice(4, -disp - 4))
    valid_r = dr[inner_r] > 0
    assert valid_r.mean() > 0.97
    assert np.abs(dr[inner_r][valid_r] - disp).max() < 0.5
    # the left band x < disp has no match in the right image; the LR check rejects nearly all of it
    assert (dl[:, :disp] > 0).mean() < 0.2


def test_lr_check_invalidates_occluded_pixels() -> None:
    left, right, info = layered_scene()
    occluded = np.asarray(info["occluded"])
    truth = np.asarray(info["truth"])
    raw_l, _ = sgm_raw_disparities(left, right, SGMConfig(max_disp=32))
    dl, _ = compute_disparity_pair(left, right, SGMConfig(max_disp=32, speckle_max_size=0))
    # the band's pixels farther than the census radius from the object's edges (at its edges the 9x7
    # window straddles two surfaces, so both maps are blurred there)
    core = np.zeros_like(occluded)
    core[19:45, 58:66] = True
    assert core.sum() > 0 and not (core & ~occluded).any()
    assert (raw_l[core] > 0).mean() > 0.9  # WTA alone puts a (wrong) value on the occluded pixels
    assert (dl[core] == 0).mean() > 0.97  # the LR check removes them
    assert (dl[occluded] == 0).mean() > 0.8
    visible = ~occluded
    visible[:, :24] = False  # left image band without a match
    visible[:3] = visible[-3:] = False
    kept = visible & (dl > 0)
    assert kept.sum() / visible.sum() > 0.9
    assert (np.abs(dl[kept] - truth[kept]) < 1.0).mean() > 0.99


def test_subpixel_refinement_moves_off_the_integer_grid() -> None:
    # a texture shifted by 7.5 px: box-downsample a 2x texture shifted by 15 high-res pixels
    rng = np.random.default_rng(4)
    hi = rng.integers(0, 256, (60, 2 * 160 + 15)).astype(np.float64)
    left = ((hi[:, 0:320:2] + hi[:, 1:320:2]) / 2).astype(np.uint8)
    right = ((hi[:, 15:335:2] + hi[:, 16:336:2]) / 2).astype(np.uint8)
    dl, _ = compute_disparity_pair(left, right, SGMConfig(max_disp=24))
    vals = dl[3:-3, 16:-4][dl[3:-3, 16:-4] > 0]
    assert vals.size > 0.8 * dl[3:-3, 16:-4].size
    assert abs(np.median(vals) - 7.5) < 0.3
    assert (np.abs(vals - 7.5) < 1.0).mean() > 0.95


def test_colour_gray_and_16bit_inputs_agree() -> None:
    left, right = shifted_texture(30, 70, 5, seed=5)
    cfg = SGMConfig(max_disp=16)
    gray = compute_disparity_pair(left, right, cfg)
    rgb = compute_disparity_pair(np.repeat(left[..., None], 3, 2), np.repeat(right[..., None], 3, 2), cfg)
    alpha = np.full((*left.shape, 1), 7, np.uint8)
    rgba = compute_disparity_pair(
        np.concatenate([np.repeat(left[..., None], 3, 2), alpha], 2),
        np.concatenate([np.repeat(right[..., None], 3, 2), alpha], 2),
        cfg,
    )
    deep = compute_disparity_pair(left.astype(np.uint16) * 257, right.astype(np.uint16) * 257, cfg)
    for other in (rgb, rgba, deep):
        np.testing.assert_array_equal(other[0], gray[0])
        np.testing.assert_array_equal(other[1], gray[1])


@pytest.mark.parametrize(("h", "w", "nd"), [(1, 1, 2), (5, 3, 192), (7, 17, 16), (12, 33, 40)])
def test_any_size_and_max_disp(h: int, w: int, nd: int) -> None:
    rng = np.random.default_rng(h + w)
    left = rng.integers(0, 256, (h, w)).astype(np.uint8)
    right = rng.integers(0, 256, (h, w)).astype(np.uint8)
    for matcher in ("sgm", "sgbm"):
        dl, dr = compute_disparity_pair(left, right, SGMConfig(matcher=matcher, max_disp=nd))
        for d in (dl, dr):
            assert d.shape == (h, w) and d.dtype == np.float32
            assert d.min() >= 0 and d.max() <= max(nd - 1, 16 * -(-nd // 16) - 1)


def test_threads_do_not_change_the_result() -> None:
    left, right = shifted_texture(40, 90, 6, seed=6)
    one = compute_disparity_pair(left, right, SGMConfig(max_disp=24, threads=1))
    two = compute_disparity_pair(left, right, SGMConfig(max_disp=24, threads=2))
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"matcher": "bm"},
        {"max_disp": 1},
        {"p1": 10, "p2": 5},
        {"p2": 9000},
        {"p2_gamma": -1.0},
        {"lr_max_diff_px": -0.5},
        {"sgbm_block_size": 4},
        {"threads": 0},
    ],
)
def test_config_rejects_bad_values(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SGMConfig(**kwargs)  # type: ignore[arg-type]


def test_shape_mismatch_is_an_error() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        compute_disparity_pair(np.zeros((10, 20), np.uint8), np.zeros((10, 21), np.uint8))


def _kitti() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pair = load_pairs(DATA)[0]
    assert pair.left.shape == (375, 1242, 3)
    return pair.left, pair.right, pair.gt_disp_px


def test_kitti_accuracy_regression() -> None:
    """Paper §4: 96.1 % of the proxy pixels within 3 px of the LiDAR GT; here also >= 80 % GT coverage."""
    left, right, gt = _kitti()
    dl, dr = compute_disparity_pair(left, right, SGMConfig())
    acc3, density, epe = score(dl, gt)
    assert acc3 >= 96.1
    assert density >= 80.0
    assert epe < 1.0
    # the right-view map agrees with the left one where both are valid (it has no GT of its own)
    ys, xs = np.nonzero(dl > 0)
    xr = np.floor(xs - dl[ys, xs] + 0.5).astype(int)
    assert (np.abs(dr[ys, xr] - dl[ys, xs]) <= 1.0).mean() > 0.97


def test_sgbm_matcher_on_cones() -> None:
    pair = load_pairs(DATA)[1]
    dl, _ = compute_disparity_pair(pair.left, pair.right, SGMConfig(matcher="sgbm", max_disp=pair.max_disp))
    acc3, density, _ = score(dl, pair.gt_disp_px)
    assert acc3 > 94.0 and density > 80.0
