"""Stage 1: multi-scale shared feature extractor ("Stem_Block", docs/network.md#feature-extractor-stem).

Contract: image (B, 3, H, W) in [0, 1], H and W multiples of 64 ->
`StemFeatures(f0=(B, 32, H, W), f1=(B, 64, H/2, W/2), f2=(B, 128, H/4, W/4))`.
conv2 is 5x5 as in the reference code (the paper text says 4x4; 5x5 gives the paper's 0.51 M parameters).
"""

from __future__ import annotations

from typing import NamedTuple

from torch import Tensor, nn

from model.layers import ConvReLU, DeconvReLU


class StemFeatures(NamedTuple):
    """Features shared by both later stages. Names follow the paper (F^s at scale s)."""

    f0: Tensor  # up_conv12: (B, 32, H, W)
    f1: Tensor  # conv1: (B, 64, H/2, W/2)
    f2: Tensor  # conv2: (B, 128, H/4, W/4)


class FeatureExtractor(nn.Module):
    """conv1 7x7/2 -> conv2 5x5/2; both upsampled to full resolution (4x4/2 and 8x8/4 deconvs, 32 ch each)
    and fused by a 1x1 conv. 511,456 parameters."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = ConvReLU(3, 64, 7, 2)
        self.up_conv1 = DeconvReLU(64, 32, 4, 2)
        self.conv2 = ConvReLU(64, 128, 5, 2)
        self.up_conv2 = DeconvReLU(128, 32, 8, 4)
        self.up_conv12 = ConvReLU(64, 32, 1, 1)

    def forward(self, image: Tensor) -> StemFeatures:
        conv1 = self.conv1(image)  # (B, 64, H/2, W/2)
        conv2 = self.conv2(conv1)  # (B, 128, H/4, W/4)
        # 1x1 conv of cat[up_conv1, up_conv2] (B, 64, H, W), without materialising the concat
        fused = self.up_conv12([self.up_conv1(conv1), self.up_conv2(conv2)])
        return StemFeatures(f0=fused, f1=conv1, f2=conv2)
