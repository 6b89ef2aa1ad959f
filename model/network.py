"""The monoResMatch network: stem -> initial disparity estimator -> refinement (docs/network.md#overview).

`build_model(config)` assembles the three stages (RAFT-style: stages are built separately and injected).
The forward takes the left image (B, 3, H, W) in [0, 1], H and W multiples of 64, and returns a
`NetworkOutput`; `refined[0]` (B, 1, H, W), in pixels of the input image, is the network's answer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from torch import Tensor, nn

from model.initial import InitialDisparityEstimator
from model.refinement import DisparityRefinement
from model.sizes import SIZE_MULTIPLE
from model.stem import FeatureExtractor

#: Exact parameter count of the reference network (docs/network.md#parameter-count).
REFERENCE_PARAMETER_COUNT = 42_585_857


@dataclass(frozen=True)
class ModelConfig:
    """Network hyper-parameters. The defaults are the paper's network."""

    corr_max_disp: int = 20  # ± horizontal search of the refinement correlation, px at H/2


class NetworkOutput(NamedTuple):
    """`initial[s]`: (B, 2, H/2^s, W/2^s), s = 0..6, channel 0 = left, 1 = right, px@s.
    `refined[s]`: (B, 1, H/2^s, W/2^s), s = 0..2, left, px@s. `refined[0]` is the network's answer."""

    initial: tuple[Tensor, ...]
    refined: tuple[Tensor, ...]


class MonoResMatch(nn.Module):
    """Composite network; each stage is an injected module with its own contract."""

    def __init__(
        self,
        stem: nn.Module,
        initial: nn.Module,
        refinement: nn.Module,
        config: ModelConfig | None = None,
    ) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.stem = stem
        self.initial = initial
        self.refinement = refinement

    def forward(self, image: Tensor) -> NetworkOutput:
        height, width = image.shape[-2], image.shape[-1]
        if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
            raise ValueError(
                f"monoResMatch needs H and W to be multiples of {SIZE_MULTIPLE}; got H={height}, W={width}"
            )
        features = self.stem(image)
        initial = self.initial(features)
        refined = self.refinement(features, initial)
        return NetworkOutput(initial=tuple(initial), refined=tuple(refined))


def build_model(config: ModelConfig | None = None) -> MonoResMatch:
    """The paper's network (default config), initialised as the reference (Xavier normal, zero bias)."""
    config = config or ModelConfig()
    return MonoResMatch(
        stem=FeatureExtractor(),
        initial=InitialDisparityEstimator(),
        refinement=DisparityRefinement(corr_max_disp=config.corr_max_disp),
        config=config,
    )


def count_parameters(module: nn.Module) -> int:
    """Number of trainable scalars (weights + biases)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
