"""Stage 3: disparity refinement ("Disparity_Refinement", docs/network.md#disparity-refinement).

Contract: `StemFeatures` and the initial disparities (disp0, disp1, disp2, px@s, 2 channels L/R) ->
(r_res0, r_res1, r_res2), refined *left* disparities (B, 1, H/2^s, W/2^s) in px@s.

As in the reference code (and unlike the paper's figure) there is no explicit residual sum: the initial
disparity is concatenated to the last conv of each scale, whose ReLU output *is* the refined disparity;
and the synthesised right features F~_R^0 are not an input of r_conv0 (66 = 32 + 2 + 32 channels).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from model.layers import ConvReLU, DeconvReLU, correlation_1d, warp_left, warp_right
from model.stem import StemFeatures


class RefinementInputs(NamedTuple):
    """Intermediate tensors of the refinement, exposed for tests against the reference (golden arrays)."""

    conv1b: Tensor  # F^1 warped to the right view with d_R^1: (B, 64, H/2, W/2)
    e_l: Tensor  # |F^0 - back-warped synthesised right F^0|: (B, 32, H, W)


class DisparityRefinement(nn.Module):
    """598,045 parameters. Module names are the reference variable scopes (`upres2` / `upres1` live in the TF
    scopes `r_iconv1` / `r_iconv0`)."""

    def __init__(self, corr_max_disp: int = 20) -> None:
        super().__init__()
        self.corr_max_disp = corr_max_disp
        corr_ch = 2 * corr_max_disp + 1
        self.r_conv0 = ConvReLU(66, 32, 3, 1)
        self.r_conv1 = ConvReLU(32, 64, 3, 2)
        self.c_conv1a = ConvReLU(64, 16, 3, 1)
        self.c_conv1b = ConvReLU(64, 16, 3, 1)
        self.r_conv1_1 = ConvReLU(corr_ch + 64, 64, 3, 1)
        self.r_conv2 = ConvReLU(64, 128, 3, 2)
        self.r_conv2_1 = ConvReLU(128, 128, 3, 1)
        self.r_res2 = ConvReLU(130, 1, 3, 1)
        self.r_upconv1 = DeconvReLU(128, 64, 4, 2)
        self.upres2 = DeconvReLU(1, 2, 4, 2)
        self.r_iconv1 = ConvReLU(130, 64, 3, 1)
        self.r_res1 = ConvReLU(66, 1, 3, 1)
        self.r_upconv0 = DeconvReLU(64, 32, 4, 2)
        self.upres1 = DeconvReLU(1, 2, 4, 2)
        self.r_iconv0 = ConvReLU(66, 32, 3, 1)
        self.r_res0 = ConvReLU(34, 1, 3, 1)

    @staticmethod
    def warped_inputs(features: StemFeatures, disp0_px: Tensor, disp1_px: Tensor) -> RefinementInputs:
        """The two warps of the reference: F^1 sampled at x + d_R^1, and e_L from F^0 warped right with d_R^0
        and back left with d_L^0. No stop-gradient: losses reach the initial disparities through them."""
        conv1b = warp_right(features.f1, disp1_px[:, 1:2])
        synth_right_f0 = warp_right(features.f0, disp0_px[:, 1:2])
        e_l = torch.abs(features.f0 - warp_left(synth_right_f0, disp0_px[:, 0:1]))
        return RefinementInputs(conv1b=conv1b, e_l=e_l)

    def forward(
        self, features: StemFeatures, initial_px: tuple[Tensor, ...]
    ) -> tuple[Tensor, Tensor, Tensor]:
        disp0, disp1, disp2 = initial_px[0], initial_px[1], initial_px[2]
        warped = self.warped_inputs(features, disp0, disp1)
        r_conv0 = self.r_conv0([warped.e_l, disp0, features.f0])  # (B, 32, H, W)
        r_conv1 = self.r_conv1(r_conv0)  # (B, 64, H/2, W/2)
        corr = correlation_1d(
            self.c_conv1a(features.f1), self.c_conv1b(warped.conv1b), self.corr_max_disp
        )  # (B, 41, H/2, W/2)
        r_conv1_1 = self.r_conv1_1([corr, r_conv1])  # (B, 64, H/2, W/2)
        r_conv2_1 = self.r_conv2_1(self.r_conv2(r_conv1_1))  # (B, 128, H/4, W/4)
        r_res2 = self.r_res2([r_conv2_1, disp2])  # (B, 1, H/4, W/4) px@2
        r_iconv1 = self.r_iconv1([self.r_upconv1(r_conv2_1), self.upres2(r_res2), r_conv1_1])
        r_res1 = self.r_res1([r_iconv1, disp1])  # (B, 1, H/2, W/2) px@1
        r_iconv0 = self.r_iconv0([self.r_upconv0(r_iconv1), self.upres1(r_res1), r_conv0])
        r_res0 = self.r_res0([r_iconv0, disp0])  # (B, 1, H, W) px@0
        return r_res0, r_res1, r_res2
