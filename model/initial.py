"""Stage 2: initial disparity estimator (docs/network.md#initial-disparity-estimator).

The reference's "Disparity_Estimation": a DispNet-style encoder-decoder on F^2 (no correlation).
Contract: `StemFeatures` -> 7 maps `disp_px[s]` of shape (B, 2, H/2^s, W/2^s), s = 0..6; channel 0 = left
disparity d_L, channel 1 = right disparity d_R, both in pixels at that scale (px@s), ReLU-ed (no sigmoid).
"""

from __future__ import annotations

from torch import Tensor, nn

from model.layers import ConvReLU, DeconvReLU
from model.stem import StemFeatures

# Encoder (name, cin, cout, stride) in reference order, from conv_redir on F^2 (H/4) down to conv6_1 (H/64).
_ENCODER = (
    ("conv_redir", 128, 64, 1, 1),
    ("conv3", 64, 256, 3, 2),
    ("conv3_1", 256, 256, 3, 1),
    ("conv4", 256, 512, 3, 2),
    ("conv4_1", 512, 512, 3, 1),
    ("conv5", 512, 512, 3, 2),
    ("conv5_1", 512, 512, 3, 1),
    ("conv6", 512, 1024, 3, 2),
    ("conv6_1", 1024, 1024, 3, 1),
)
# Decoder level s = 5..0: (upconv cin, upconv cout, skip channels). iconv_s input = cat[upconv_s, updisp_{s+1}, skip].
_DECODER = {
    5: (1024, 512, 512),
    4: (512, 256, 512),
    3: (256, 128, 256),
    2: (128, 64, 128),
    1: (64, 32, 64),
    0: (32, 16, 32),
}
NUM_SCALES = 7


class InitialDisparityEstimator(nn.Module):
    """41,476,356 parameters. Module names are the reference variable scopes (`dispK` = `dispK_lossK`,
    `updispK` lives in the TF scope of `iconv(K-1)`)."""

    def __init__(self) -> None:
        super().__init__()
        for name, cin, cout, k, s in _ENCODER:
            self.add_module(name, ConvReLU(cin, cout, k, s))
        self.disp6 = ConvReLU(1024, 2, 3, 1)
        for s, (up_in, up_out, skip) in _DECODER.items():
            self.add_module(f"upconv{s}", DeconvReLU(up_in, up_out, 4, 2))
            self.add_module(f"updisp{s + 1}", DeconvReLU(2, 1, 4, 2))
            self.add_module(f"iconv{s}", ConvReLU(up_out + 1 + skip, up_out if s else 32, 3, 1))
            self.add_module(f"disp{s}", ConvReLU(up_out if s else 32, 2, 3, 1))

    def forward(self, features: StemFeatures) -> tuple[Tensor, ...]:
        x = features.f2
        skips: dict[str, Tensor] = {}
        for name, *_ in _ENCODER:
            x = getattr(self, name)(x)
            skips[name] = x
        # Skip connections: conv5_1 / conv4_1 / conv3_1, then the stem's F^2, F^1, F^0
        # (docs/network.md#initial-disparity-estimator).
        skip_for = {
            5: skips["conv5_1"],
            4: skips["conv4_1"],
            3: skips["conv3_1"],
            2: features.f2,
            1: features.f1,
            0: features.f0,
        }
        disp = self.disp6(x)  # (B, 2, H/64, W/64)
        disps = [disp]
        for s in range(5, -1, -1):
            up = getattr(self, f"upconv{s}")(x)  # (B, C_s, H/2^s, W/2^s)
            updisp = getattr(self, f"updisp{s + 1}")(disp)  # (B, 1, H/2^s, W/2^s)
            x = getattr(self, f"iconv{s}")([up, updisp, skip_for[s]])  # conv of their concat
            disp = getattr(self, f"disp{s}")(x)  # (B, 2, H/2^s, W/2^s) px@s
            disps.append(disp)
        return tuple(reversed(disps))  # disp0 .. disp6
