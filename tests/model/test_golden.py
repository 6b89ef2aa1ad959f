"""The network against the authors' own TF forward pass (tests/data/golden, case A, 128x256).

Weights follow the golden README's recipe exactly (`benchmarks.recipe`); thresholds are the README's recommended
pass thresholds (>= 10x over float32 noise, far below what a wrong padding, sampler or ReLU gives).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.recipe import load_recipe, recipe_weights, write_recipe_checkpoint
from model import build_model, load_checkpoint
from model.layers import correlation_1d
from model.network import MonoResMatch
from model.stem import StemFeatures
from tests.conftest import GOLDEN as GOLDEN_DIR

GOLDEN = GOLDEN_DIR / "case_a_128x256.npz"
DISP_TOL = 2e-4
FEATURE_TOL = 1e-4
WARPED_TOL = 1e-3
#: our warp fed the golden inputs (8.7e-6 measured); see test_refinement_intermediates_match
WARP_EXACT_TOL = 2e-5


def nchw(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a).permute(0, 3, 1, 2)


def max_diff(ours: torch.Tensor, golden: np.ndarray) -> float:
    return float((ours - nchw(golden)).abs().max())


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    return dict(np.load(GOLDEN))


@pytest.fixture(scope="module")
def net() -> MonoResMatch:
    model = build_model().eval()
    load_recipe(model, head_bias=4.0)
    return model


def test_recipe_reproduces_weight_sums(golden: dict[str, np.ndarray]) -> None:
    weights = recipe_weights(1000, 4.0)
    sums = np.array([np.abs(w.astype(np.float64)).sum() for w in weights.values()], dtype=np.float32)
    np.testing.assert_array_equal(sums, golden["recipe_weight_abs_sum"])


def test_forward_matches_tf_graph(net: MonoResMatch, golden: dict[str, np.ndarray]) -> None:
    with torch.no_grad():
        image = nchw(golden["input"])
        feats = net.stem(image)
        out = net(image)
    assert max_diff(feats.f1, golden["conv1"]) <= FEATURE_TOL
    assert max_diff(feats.f2, golden["conv2"]) <= FEATURE_TOL
    assert max_diff(feats.f0, golden["up_conv12"]) <= FEATURE_TOL
    for s in range(7):
        assert max_diff(out.initial[s], golden[f"disp{s}"]) <= DISP_TOL, f"disp{s}"
    for s in range(3):
        assert max_diff(out.refined[s], golden[f"r_res{s}"]) <= DISP_TOL, f"r_res{s}"


def test_refinement_intermediates_match(net: MonoResMatch, golden: dict[str, np.ndarray]) -> None:
    """Fed the golden stem features and initial disparities, the warps match to WARP_EXACT_TOL.

    The golden README's float32 port is bit-exact here because it rounds x = j + d to float32 like TF; our
    warp computes the column in integers (a documented deviation, see `model.layers._sample_horizontal`),
    which moves the sample by the rounding TF makes: 8.7e-6 at most here, the same size as the README's
    float64-port-vs-golden figure (<= 9.4e-6), and 100x inside its 1e-3 threshold for warped tensors."""
    feats = StemFeatures(f0=nchw(golden["up_conv12"]), f1=nchw(golden["conv1"]), f2=nchw(golden["conv2"]))
    disps = tuple(nchw(golden[f"disp{s}"]) for s in range(7))
    ref = net.refinement
    with torch.no_grad():
        warped = ref.warped_inputs(feats, disps[0], disps[1])
        c_a = ref.c_conv1a(feats.f1)
        c_b = ref.c_conv1b(warped.conv1b)
        corr = correlation_1d(c_a, c_b, 20)
        refined = ref(feats, disps)
    assert max_diff(warped.conv1b, golden["conv1b"]) <= WARP_EXACT_TOL
    assert max_diff(warped.e_l, golden["e_L"]) <= WARP_EXACT_TOL
    assert max_diff(c_a, golden["c_conv1a"]) <= FEATURE_TOL
    assert max_diff(c_b, golden["c_conv1b"]) <= WARPED_TOL
    assert max_diff(corr, golden["r_corr"]) <= FEATURE_TOL
    for s in range(3):
        assert max_diff(refined[s], golden[f"r_res{s}"]) <= 3e-5, f"r_res{s}"


def test_head_relu_with_zero_head_bias(golden: dict[str, np.ndarray]) -> None:
    """With HEAD_BIAS = 0 the heads' ReLU clips: catches a missing ReLU on the disparity heads."""
    model = build_model().eval()
    load_recipe(model, head_bias=0.0)
    with torch.no_grad():
        out = model(nchw(golden["input"]))
    for s in range(7):
        assert max_diff(out.initial[s], golden[f"headbias0_disp{s}"]) <= DISP_TOL, f"disp{s}"
    for s in range(3):
        assert max_diff(out.refined[s], golden[f"headbias0_r_res{s}"]) <= DISP_TOL, f"r_res{s}"


def test_recipe_checkpoint_reproduces_tf_graph(tmp_path: Path, golden: dict[str, np.ndarray]) -> None:
    """The checkpoint that `python -m benchmarks.recipe` writes is the recipe network, rebuilt from the file."""
    write_recipe_checkpoint(tmp_path / "recipe.pt")
    model = load_checkpoint(tmp_path / "recipe.pt")
    with torch.no_grad():
        out = model(nchw(golden["input"]))
    for s in range(3):
        assert max_diff(out.refined[s], golden[f"r_res{s}"]) <= DISP_TOL, f"r_res{s}"
