"""Losses (docs/network.md#losses) against independent numpy computations, plus the combining module on a real
network."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from numpy.lib.stride_tricks import sliding_window_view

from model import build_model
from model.losses import (
    LOSS_TERMS,
    LossConfig,
    MonoResMatchLoss,
    appearance_loss,
    berhu_loss,
    smoothness_loss,
    ssim_loss_map,
    upsample_disparity,
)
from model.network import NetworkOutput
from tests.model.test_layers import np_resize_bilinear_tf, np_warp

# ---------------------------------------------------------------------------------------------------------
# numpy references, float64, NCHW


def np_ssim_loss_map(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """clip((1 - SSIM) / 2, 0, 1) with 3x3 'VALID' windows: (B, C, H, W) -> (B, C, H - 2, W - 2)."""
    c1, c2 = 0.01**2, 0.03**2
    wx = sliding_window_view(x.astype(np.float64), (3, 3), axis=(2, 3))  # (B, C, H-2, W-2, 3, 3)
    wy = sliding_window_view(y.astype(np.float64), (3, 3), axis=(2, 3))
    mu_x, mu_y = wx.mean(axis=(-2, -1)), wy.mean(axis=(-2, -1))
    var_x = (wx**2).mean(axis=(-2, -1)) - mu_x**2
    var_y = (wy**2).mean(axis=(-2, -1)) - mu_y**2
    cov = (wx * wy).mean(axis=(-2, -1)) - mu_x * mu_y
    ssim = (2 * mu_x * mu_y + c1) * (2 * cov + c2) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return np.clip((1 - ssim) / 2, 0, 1)


def np_appearance(est: np.ndarray, target: np.ndarray, alpha: float = 0.85) -> float:
    l1 = np.abs(est.astype(np.float64) - target).mean()
    return float(alpha * np_ssim_loss_map(est, target).mean() + (1 - alpha) * l1)


def np_smoothness(disp: np.ndarray, image: np.ndarray) -> float:
    """mean |g_x(d) w_x + g_y(d) w_y|, g(t) = t[i] - t[i+1] with 0 in the last column / row."""
    d, img = disp.astype(np.float64), image.astype(np.float64)

    def gx(t: np.ndarray) -> np.ndarray:
        g = np.zeros_like(t)
        g[..., :-1] = t[..., :-1] - t[..., 1:]
        return g

    def gy(t: np.ndarray) -> np.ndarray:
        g = np.zeros_like(t)
        g[..., :-1, :] = t[..., :-1, :] - t[..., 1:, :]
        return g

    w_x = np.exp(-np.abs(gx(img)).mean(axis=1, keepdims=True))
    w_y = np.exp(-np.abs(gy(img)).mean(axis=1, keepdims=True))
    return float(np.abs(gx(d) * w_x + gy(d) * w_y).mean())


def np_berhu(pred: np.ndarray, proxy: np.ndarray) -> float:
    e = np.abs(pred.astype(np.float64) - proxy)
    c = 0.2 * e.max()
    per_pixel = np.array([v if v <= c else (v * v + c * c) / (2 * c) for v in e.ravel()]).reshape(e.shape)
    mask = proxy > 0
    return float((per_pixel * mask).sum() / max(mask.sum(), 1))


def np_total_terms(
    initial: list[np.ndarray],
    refined: list[np.ndarray],
    left,
    right,
    proxy_left,
    proxy_right,
    cfg: LossConfig,
) -> dict[str, float]:
    """The whole of docs/network.md#losses in numpy: x 2^s, legacy resize, reference warps, the three
    losses."""
    height, width = left.shape[-2:]
    terms = dict.fromkeys(LOSS_TERMS, 0.0)
    for s in range(cfg.scales_initial):
        disp = np_resize_bilinear_tf(initial[s] * 2.0**s, height, width)
        d_left, d_right = disp[:, 0:1], disp[:, 1:2]
        terms["image"] += np_appearance(np_warp(right, d_left, -1), left, cfg.alpha_ssim)
        terms["image"] += np_appearance(np_warp(left, d_right, +1), right, cfg.alpha_ssim)
        terms["smoothness"] += np_smoothness(d_left, left) + np_smoothness(d_right, right)
        terms["proxy"] += np_berhu(d_left, proxy_left) + np_berhu(d_right, proxy_right)
    for s in range(cfg.scales_refined):
        d_left = np_resize_bilinear_tf(refined[s] * 2.0**s, height, width)
        terms["image_refined"] += np_appearance(np_warp(right, d_left, -1), left, cfg.alpha_ssim)
        terms["smoothness_refined"] += np_smoothness(d_left, left)
        terms["proxy_refined"] += np_berhu(d_left, proxy_left)
    terms["total"] = (
        cfg.alpha_proxy * (terms["proxy"] + terms["proxy_refined"])
        + cfg.alpha_appearance * (terms["image"] + terms["image_refined"])
        + cfg.alpha_smoothness * (terms["smoothness"] + terms["smoothness_refined"])
    )
    return terms


def _uniform(seed: int, shape: tuple[int, ...], low: float = 0.0, high: float = 1.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(low, high, shape).astype(np.float32)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a)


# ---------------------------------------------------------------------------------------------------------
# pure functions


def test_ssim_loss_map_matches_numpy_valid_pooling() -> None:
    x, y = _uniform(0, (2, 3, 7, 9)), _uniform(1, (2, 3, 7, 9))
    out = ssim_loss_map(_t(x), _t(y))
    assert out.shape == (2, 3, 5, 7)  # 'VALID': no padding
    np.testing.assert_allclose(out.numpy(), np_ssim_loss_map(x, y), rtol=1e-4, atol=1e-6)


def test_appearance_loss_matches_numpy_and_uses_alpha() -> None:
    est, target = _uniform(2, (2, 3, 8, 10)), _uniform(3, (2, 3, 8, 10))
    for alpha in (0.85, 0.0, 1.0):
        got = float(appearance_loss(_t(est), _t(target), alpha))
        assert got == pytest.approx(np_appearance(est, target, alpha), rel=1e-5)
    l1 = np.abs(est - target).mean()
    assert float(appearance_loss(_t(est), _t(target), 0.0)) == pytest.approx(l1, rel=1e-5)


def test_appearance_loss_is_zero_for_identical_images() -> None:
    image = _t(_uniform(4, (2, 3, 16, 20)))
    assert float(appearance_loss(image, image.clone())) == pytest.approx(0.0, abs=1e-6)
    assert float(appearance_loss(image, torch.flip(image, dims=[-1]))) > 0.05


def test_smoothness_matches_numpy() -> None:
    disp = _uniform(5, (2, 1, 6, 11), 0.0, 30.0)
    image = _uniform(6, (2, 3, 6, 11))
    assert float(smoothness_loss(_t(disp), _t(image))) == pytest.approx(np_smoothness(disp, image), rel=1e-5)


def test_smoothness_is_abs_of_sum_not_sum_of_abs() -> None:
    # d = x - y (a plane): g_x(d) = -1, g_y(d) = +1 inside, so with a flat image the two cancel
    rows, cols = np.mgrid[0:5, 0:7].astype(np.float32)
    disp = (cols - rows)[None, None]
    flat = np.full((1, 3, 5, 7), 0.5, dtype=np.float32)
    got = float(smoothness_loss(_t(disp), _t(flat)))
    # only the last row (g_y = 0, g_x = -1) and the last column (g_x = 0, g_y = 1) remain, not the corner
    assert got == pytest.approx((6 + 4) / 35, rel=1e-6)
    assert got == pytest.approx(np_smoothness(disp, flat), rel=1e-6)


def test_smoothness_weight_is_edge_aware() -> None:
    disp = _uniform(7, (1, 1, 6, 8), 0.0, 10.0)
    flat = np.zeros((1, 3, 6, 8), dtype=np.float32)
    edges = _uniform(8, (1, 3, 6, 8))
    assert float(smoothness_loss(_t(disp), _t(edges))) < float(smoothness_loss(_t(disp), _t(flat)))


def test_berhu_known_answer_with_c_over_invalid_pixels() -> None:
    # e = [10 (invalid proxy), 1, 3] -> c = 0.2 * 10 = 2 (the invalid pixel sets c);
    # berHu(1) = 1 (L1 side), berHu(3) = (9 + 4) / 4 = 3.25 (L2 side); N_valid = 2
    pred = torch.tensor([10.0, 3.0, 4.0]).view(1, 1, 1, 3).requires_grad_(True)
    proxy = torch.tensor([0.0, 2.0, 1.0]).view(1, 1, 1, 3)
    loss = berhu_loss(pred, proxy)
    assert float(loss) == pytest.approx((1.0 + 3.25) / 2)
    loss.backward()
    assert pred.grad is not None
    # c is not stop-gradiented: d/dc (e^2 + c^2) / 2c = 1/2 - e^2 / (2 c^2) = -0.625 at e = 3, c = 2,
    # and dc/d pred_0 = 0.2 -> the invalid pixel still gets 0.2 * -0.625 / 2 = -0.0625
    expected = torch.tensor([0.2 * -0.625 / 2, 1.0 / 2, (3.0 / 2) / 2])
    torch.testing.assert_close(pred.grad.view(3), expected)


def test_berhu_matches_numpy_on_both_sides_of_c() -> None:
    pred = _uniform(9, (2, 1, 8, 12), 0.0, 40.0)
    proxy = _uniform(10, (2, 1, 8, 12), 0.0, 40.0)
    proxy[_uniform(11, proxy.shape) < 0.3] = 0.0  # 30 % invalid
    e = np.abs(pred - proxy)
    c = 0.2 * e.max()
    valid = proxy > 0
    assert (e[valid] <= c).sum() > 10 and (e[valid] > c).sum() > 10  # both branches are exercised
    assert float(berhu_loss(_t(pred), _t(proxy))) == pytest.approx(np_berhu(pred, proxy), rel=1e-5)


def test_berhu_mask_and_n_valid() -> None:
    pred = _uniform(12, (2, 1, 4, 5), 1.0, 9.0)
    proxy = _uniform(13, (2, 1, 4, 5), 1.0, 9.0)
    base = float(berhu_loss(_t(pred), _t(proxy)))
    # invalid pixels (0) contribute nothing and are not counted: the loss equals the mean over valid ones
    e = np.abs(pred.astype(np.float64) - proxy)
    c = 0.2 * e.max()
    berhu = np.where(e <= c, e, (e**2 + c**2) / (2 * c))
    assert base == pytest.approx(berhu.mean(), rel=1e-5)
    # invalidating pixels leaves c unchanged (it is over the whole tensor) and divides by the valid count
    masked = proxy.copy()
    masked[0, 0, :2] = 0.0
    e_masked = np.abs(pred.astype(np.float64) - masked)
    c_masked = 0.2 * e_masked.max()
    berhu_masked = np.where(e_masked <= c_masked, e_masked, (e_masked**2 + c_masked**2) / (2 * c_masked))
    valid = masked > 0
    got = float(berhu_loss(_t(pred), _t(masked)))
    assert got == pytest.approx(berhu_masked[valid].sum() / valid.sum(), rel=1e-5)
    assert got == pytest.approx(np_berhu(pred, masked), rel=1e-5)
    # all invalid: N_valid = max(0, 1) -> loss 0, finite gradients
    pred_t = _t(pred).requires_grad_(True)
    loss = berhu_loss(pred_t, torch.zeros_like(pred_t))
    assert float(loss) == 0.0
    loss.backward()
    assert pred_t.grad is not None and torch.isfinite(pred_t.grad).all()
    # a single valid pixel: N_valid = 1, not the batch size
    one = np.zeros_like(proxy)
    one[1, 0, 2, 3] = 5.0
    assert float(berhu_loss(_t(pred), _t(one))) == pytest.approx(np_berhu(pred, one), rel=1e-5)


def test_berhu_zero_error_has_finite_gradient() -> None:
    proxy = torch.full((1, 1, 3, 3), 4.0)
    pred = proxy.clone().requires_grad_(True)
    loss = berhu_loss(pred, proxy)
    loss.backward()
    assert float(loss) == 0.0
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("scale", [0, 1, 2, 3])
def test_upsample_disparity_scales_by_2s_then_tf_resize(scale: int) -> None:
    size = (32, 48)
    disp = _uniform(14 + scale, (2, 2, 32 >> scale, 48 >> scale), 0.0, 5.0)
    out = upsample_disparity(_t(disp), scale, size)
    assert out.shape == (2, 2, *size)
    np.testing.assert_allclose(
        out.numpy(), np_resize_bilinear_tf(disp * 2.0**scale, *size), rtol=1e-5, atol=1e-5
    )


# ---------------------------------------------------------------------------------------------------------
# combining module


def _fake_case(seed: int, batch: int = 2, height: int = 16, width: int = 32):
    """Random NetworkOutput (7 initial, 3 refined, px@s) and inputs; a fifth of the proxies invalid."""
    initial = [_uniform(seed + s, (batch, 2, height >> s, width >> s), 0.0, 6.0 / 2**s) for s in range(7)]
    refined = [
        _uniform(seed + 10 + s, (batch, 1, height >> s, width >> s), 0.0, 6.0 / 2**s) for s in range(3)
    ]
    left = _uniform(seed + 20, (batch, 3, height, width))
    right = _uniform(seed + 21, (batch, 3, height, width))
    proxies = []
    for k in (22, 23):
        proxy = _uniform(seed + k, (batch, 1, height, width), 0.5, 6.0)
        proxy[_uniform(seed + k + 10, proxy.shape) < 0.2] = 0.0
        proxies.append(proxy)
    return initial, refined, left, right, proxies[0], proxies[1]


@pytest.mark.parametrize(
    "cfg",
    [LossConfig(), LossConfig(alpha_appearance=0.7, alpha_smoothness=0.3, alpha_proxy=2.0, alpha_ssim=0.5)],
)
def test_module_matches_numpy_spec(cfg: LossConfig) -> None:
    initial, refined, left, right, proxy_left, proxy_right = _fake_case(100)
    output = NetworkOutput(initial=tuple(map(_t, initial)), refined=tuple(map(_t, refined)))
    terms = MonoResMatchLoss(cfg)(output, _t(left), _t(right), _t(proxy_left), _t(proxy_right))
    assert tuple(terms) == LOSS_TERMS
    assert all(t.ndim == 0 for t in terms.values())
    expected = np_total_terms(initial, refined, left, right, proxy_left, proxy_right, cfg)
    for name in LOSS_TERMS:
        assert float(terms[name]) == pytest.approx(expected[name], rel=1e-4), name


def test_total_is_weighted_sum_of_terms() -> None:
    initial, refined, left, right, proxy_left, proxy_right = _fake_case(200)
    output = NetworkOutput(initial=tuple(map(_t, initial)), refined=tuple(map(_t, refined)))
    cfg = LossConfig(alpha_appearance=0.5, alpha_smoothness=0.25, alpha_proxy=3.0)
    t = MonoResMatchLoss(cfg)(output, _t(left), _t(right), _t(proxy_left), _t(proxy_right))
    expected = (
        3.0 * (t["proxy"] + t["proxy_refined"])
        + 0.5 * (t["image"] + t["image_refined"])
        + 0.25 * (t["smoothness"] + t["smoothness_refined"])
    )
    torch.testing.assert_close(t["total"], expected)
    assert all(float(t[name]) > 0 for name in LOSS_TERMS)


def test_module_uses_only_the_configured_scales() -> None:
    initial, refined, left, right, proxy_left, proxy_right = _fake_case(300)
    base = [_t(a) for a in initial]
    changed = list(base)
    changed[4] = changed[4] + 100.0  # disp4..6 are not supervised with n_i = 4
    args = (_t(left), _t(right), _t(proxy_left), _t(proxy_right))
    loss = MonoResMatchLoss()
    a = loss(NetworkOutput(tuple(base), tuple(map(_t, refined))), *args)
    b = loss(NetworkOutput(tuple(changed), tuple(map(_t, refined))), *args)
    torch.testing.assert_close(a["total"], b["total"])
    five = MonoResMatchLoss(dataclasses.replace(LossConfig(), scales_initial=5))
    c = five(NetworkOutput(tuple(changed), tuple(map(_t, refined))), *args)
    assert float(c["proxy"]) > float(a["proxy"]) + 10


def test_module_rejects_mismatched_shapes() -> None:
    initial, refined, left, right, proxy_left, proxy_right = _fake_case(400)
    output = NetworkOutput(initial=tuple(map(_t, initial)), refined=tuple(map(_t, refined)))
    with pytest.raises(ValueError, match="proxy_right"):
        MonoResMatchLoss()(output, _t(left), _t(right), _t(proxy_left), _t(proxy_right[..., :-1]))
    with pytest.raises(ValueError, match="scales_refined"):
        LossConfig(scales_refined=4)


def test_gradients_reach_all_three_stages() -> None:
    torch.manual_seed(0)
    net = build_model()
    height, width = 64, 128
    left = torch.rand(1, 3, height, width)
    right = torch.roll(left, shifts=-3, dims=-1)
    proxy_left = torch.full((1, 1, height, width), 3.0)
    proxy_left[..., ::2, :] = 0.0
    proxy_right = proxy_left.clone()
    terms = MonoResMatchLoss()(net(left), left, right, proxy_left, proxy_right)
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    for stage_name in ("stem", "initial", "refinement"):
        stage = getattr(net, stage_name)
        grads = {name: p.grad for name, p in stage.named_parameters()}
        assert all(g is not None and torch.isfinite(g).all() for g in grads.values()), stage_name
        norm = torch.sqrt(sum((g.double() ** 2).sum() for g in grads.values() if g is not None))
        assert float(norm) > 0, stage_name
        # every weight tensor of every stage is reached (ReLU units can be dead, whole layers are not)
        zero = [
            name for name, g in grads.items() if name.endswith("weight") and g is not None and not g.any()
        ]
        assert not zero, f"{stage_name}: no gradient for {zero}"
