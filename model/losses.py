"""Training losses of monoResMatch (paper §3.4, docs/network.md#losses; MRM `losses.py` and
`model.py::build_losses`).

Every term is computed at full input (patch) resolution: the per-scale disparities (px@s) are multiplied by
2^s and upsampled with TF1's legacy bilinear resize (`upsample_disparity`), then compared with the full-res
images and proxies. There is no image pyramid, no per-scale weight, no occlusion mask and no left-right
consistency term.

- Appearance: 0.85 * mean(SSIM loss map, 3x3 'VALID' pooling) + 0.15 * mean(L1) of a view reconstructed by
  warping the other view (`warp_left(right, d_L)`, `warp_right(left, d_R)`), border zeros included.
- Smoothness: mean |g_x(d) * w_x + g_y(d) * w_y| (absolute value of the *sum*), w = exp(-mean_c |g(I)|).
- Proxy: berHu with c = 0.2 * max |pred - proxy| over the whole batch tensor (invalid pixels included, not
  stop-gradiented), averaged over the valid pixels (proxy > 0).

Images are (B, 3, H, W) in [0, 1]; disparities and proxies are (B, 1, H, W) in pixels of the network input.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.layers import resize_bilinear_tf, warp_left, warp_right
from model.network import NetworkOutput

_SSIM_C1 = 0.01**2
_SSIM_C2 = 0.03**2
#: Fraction of the largest absolute error that separates berHu's L1 and L2 parts (MRM `losses.py`).
BERHU_THRESHOLD = 0.2

LOSS_TERMS = ("total", "image", "image_refined", "smoothness", "smoothness_refined", "proxy", "proxy_refined")


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and scales; the defaults are MRM `main.py`'s (and the paper's)."""

    alpha_appearance: float = 1.0  # α_ap
    alpha_smoothness: float = 0.1  # α_ds
    alpha_proxy: float = 1.0  # α_ps
    alpha_ssim: float = 0.85  # SSIM share of the appearance term (the rest is L1)
    scales_initial: int = 4  # n_i: initial scales supervised (disp0..3, left and right)
    scales_refined: int = 3  # n_r: refined scales supervised (r_res0..2, left)

    def __post_init__(self) -> None:
        if not 1 <= self.scales_initial <= 7:
            raise ValueError(f"scales_initial must be in 1..7, got {self.scales_initial}")
        if not 1 <= self.scales_refined <= 3:
            raise ValueError(f"scales_refined must be in 1..3, got {self.scales_refined}")
        if not 0.0 <= self.alpha_ssim <= 1.0:
            raise ValueError(f"alpha_ssim must be in [0, 1], got {self.alpha_ssim}")


def ssim_loss_map(x: Tensor, y: Tensor) -> Tensor:
    """clip((1 - SSIM(x, y)) / 2, 0, 1) with 3x3 average pooling, stride 1, 'VALID' (no padding).

    x, y (B, C, H, W) -> (B, C, H - 2, W - 2).
    """
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _SSIM_C1) * (2 * sigma_xy + _SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + _SSIM_C1) * (sigma_x + sigma_y + _SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def appearance_loss(est: Tensor, target: Tensor, alpha: float = 0.85) -> Tensor:
    """alpha * mean(SSIM loss map) + (1 - alpha) * mean |est - target|; scalar. est, target (B, C, H, W).

    The SSIM mean runs over the (H - 2) x (W - 2) 'VALID' map, the L1 mean over all B x C x H x W values.
    """
    return alpha * ssim_loss_map(est, target).mean() + (1 - alpha) * (est - target).abs().mean()


def _gradient_x(t: Tensor) -> Tensor:
    """t[..., x] - t[..., x + 1], zero in the last column. (B, C, H, W) -> (B, C, H, W)."""
    return F.pad(t[..., :, :-1] - t[..., :, 1:], (0, 1, 0, 0))


def _gradient_y(t: Tensor) -> Tensor:
    """t[..., y, :] - t[..., y + 1, :], zero in the last row. (B, C, H, W) -> (B, C, H, W)."""
    return F.pad(t[..., :-1, :] - t[..., 1:, :], (0, 0, 0, 1))


def smoothness_loss(disp_px: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness mean |g_x(d) * w_x + g_y(d) * w_y|, w = exp(-mean_c |g(image)|); scalar.

    disp_px (B, 1, H, W) full-res pixels (not normalised by its mean), image (B, 3, H, W) of the same view.
    As MRM (and unlike monodepth) the absolute value is taken of the per-pixel *sum* of the two directions.
    """
    weight_x = torch.exp(-_gradient_x(image).abs().mean(dim=1, keepdim=True))  # (B, 1, H, W)
    weight_y = torch.exp(-_gradient_y(image).abs().mean(dim=1, keepdim=True))
    return (_gradient_x(disp_px) * weight_x + _gradient_y(disp_px) * weight_y).abs().mean()


def berhu_loss(pred_px: Tensor, proxy_px: Tensor) -> Tensor:
    """Reverse Huber over the valid proxy pixels; scalar. pred_px, proxy_px (B, 1, H, W), 0 = invalid proxy.

    e = |pred - proxy| everywhere; c = 0.2 * max(e) over the whole batch tensor, invalid pixels included
    (there e = pred), and not stop-gradiented; berHu(e) = e for e <= c, (e^2 + c^2) / (2c) otherwise.
    Result: sum(berHu * mask) / max(sum(mask), 1) with mask = proxy > 0.
    """
    abs_error = (pred_px - proxy_px).abs()
    c = BERHU_THRESHOLD * abs_error.amax()
    # c == 0 only when every error is 0, so the L1 branch is taken everywhere; the clamp only keeps the
    # unused quadratic branch finite there (0/0 would turn the gradients into NaN).
    quadratic = (abs_error * abs_error + c * c) / (2 * c.clamp_min(torch.finfo(abs_error.dtype).tiny))
    berhu = torch.where(abs_error <= c, abs_error, quadratic)
    mask = (proxy_px > 0).to(berhu.dtype)
    return (berhu * mask).sum() / mask.sum().clamp_min(1.0)


def upsample_disparity(disp_px_at_s: Tensor, scale: int, size: tuple[int, int]) -> Tensor:
    """px@s at scale s -> full-res pixels: resize_bilinear_tf(d * 2^s, size) (MRM `build_output`).

    (B, C, H/2^s, W/2^s) -> (B, C, size[0], size[1]).
    """
    return resize_bilinear_tf(disp_px_at_s * float(2**scale), size)


class MonoResMatchLoss(nn.Module):
    """Total training loss and its six terms (each summed over its scales, unweighted), for logging.

    total = α_ps (proxy + proxy_refined) + α_ap (image + image_refined)
    + α_ds (smoothness + smoothness_refined).
    """

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()

    def forward(
        self, output: NetworkOutput, left: Tensor, right: Tensor, proxy_left: Tensor, proxy_right: Tensor
    ) -> dict[str, Tensor]:
        """output: the network's on `left`; left, right (B, 3, H, W) in [0, 1]; proxy_left, proxy_right
        (B, 1, H, W) in pixels of the network input, 0 = invalid. Returns scalars keyed by `LOSS_TERMS`."""
        cfg = self.config
        self._check_inputs(output, left, right, proxy_left, proxy_right)
        size = (left.shape[-2], left.shape[-1])
        image = smoothness = proxy = left.new_zeros(())
        for s in range(cfg.scales_initial):
            disp = upsample_disparity(output.initial[s], s, size)  # (B, 2, H, W)
            disp_left, disp_right = disp[:, 0:1], disp[:, 1:2]
            image = image + appearance_loss(warp_left(right, disp_left), left, cfg.alpha_ssim)
            image = image + appearance_loss(warp_right(left, disp_right), right, cfg.alpha_ssim)
            smoothness = smoothness + smoothness_loss(disp_left, left) + smoothness_loss(disp_right, right)
            proxy = proxy + berhu_loss(disp_left, proxy_left) + berhu_loss(disp_right, proxy_right)
        image_refined = smoothness_refined = proxy_refined = left.new_zeros(())
        for s in range(cfg.scales_refined):
            disp_left = upsample_disparity(output.refined[s], s, size)  # (B, 1, H, W)
            image_refined = image_refined + appearance_loss(warp_left(right, disp_left), left, cfg.alpha_ssim)
            smoothness_refined = smoothness_refined + smoothness_loss(disp_left, left)
            proxy_refined = proxy_refined + berhu_loss(disp_left, proxy_left)
        total = (
            cfg.alpha_proxy * (proxy + proxy_refined)
            + cfg.alpha_appearance * (image + image_refined)
            + cfg.alpha_smoothness * (smoothness + smoothness_refined)
        )
        return {
            "total": total,
            "image": image,
            "image_refined": image_refined,
            "smoothness": smoothness,
            "smoothness_refined": smoothness_refined,
            "proxy": proxy,
            "proxy_refined": proxy_refined,
        }

    def _check_inputs(
        self, output: NetworkOutput, left: Tensor, right: Tensor, proxy_left: Tensor, proxy_right: Tensor
    ) -> None:
        batch, _, height, width = left.shape
        expected = {
            "right": (right, (batch, 3, height, width)),
            "proxy_left": (proxy_left, (batch, 1, height, width)),
            "proxy_right": (proxy_right, (batch, 1, height, width)),
            "output.initial[0]": (output.initial[0], (batch, 2, height, width)),
            "output.refined[0]": (output.refined[0], (batch, 1, height, width)),
        }
        if left.shape[1] != 3:
            raise ValueError(f"left must be (B, 3, H, W), got {tuple(left.shape)}")
        for name, (tensor, shape) in expected.items():
            if tuple(tensor.shape) != shape:
                raise ValueError(
                    f"{name} must be {shape} to match left {tuple(left.shape)}, got {tuple(tensor.shape)}"
                )
        if (
            len(output.initial) < self.config.scales_initial
            or len(output.refined) < self.config.scales_refined
        ):
            raise ValueError(
                f"need {self.config.scales_initial} initial and {self.config.scales_refined} refined scales, "
                f"got {len(output.initial)} and {len(output.refined)}"
            )
