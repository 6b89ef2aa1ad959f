"""Flip post-processing (numpy reference of docs/network.md#flip-post-processing) against hand-computed
values."""

from __future__ import annotations

import numpy as np
import pytest

from tests.oracles.postprocess_np import post_process_disparity


def test_borders_and_middle() -> None:
    h, w = 3, 41  # column l = k / 40
    left = np.tile(np.arange(w, dtype=np.float32), (h, 1))  # disparity of I
    flipped = np.full((h, w), 100.0, dtype=np.float32)  # disparity of fliplr(I)
    flipped[:, -1] = 7.0  # becomes column 0 once flipped back
    out = post_process_disparity(np.stack([left, flipped]))
    assert out.shape == (h, w) and out.dtype == np.float32
    assert out[0, 0] == pytest.approx(7.0)  # l = 0: l_mask 1 -> flipped prediction only
    assert out[0, 2] == pytest.approx(100.0)  # l = 0.05: still l_mask = 1
    # l = 0.075: l_mask = 0.5, r_mask = 0 -> 0.5 * r + 0.5 * mean(l, r)
    assert out[0, 3] == pytest.approx(0.5 * 100 + 0.5 * (3 + 100) / 2)
    assert out[0, 20] == pytest.approx((20 + 100) / 2)  # middle: mean
    assert out[0, 40] == pytest.approx(40.0)  # l = 1: r_mask 1 -> original prediction only
    # l = 0.925: r_mask = 0.5
    assert out[1, 37] == pytest.approx(0.5 * 37 + 0.5 * (37 + 100) / 2)


def test_matches_formula_on_random_maps() -> None:
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 80, size=(2, 6, 64))
    out = post_process_disparity(d)
    col = np.linspace(0, 1, 64)
    l_mask = 1 - np.clip(20 * (col - 0.05), 0, 1)
    r_mask = l_mask[::-1]
    r_disp = d[1][:, ::-1]
    expected = r_mask * d[0] + l_mask * r_disp + (1 - l_mask - r_mask) * 0.5 * (d[0] + r_disp)
    np.testing.assert_allclose(out, expected, rtol=1e-12)


def test_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match=r"\(2, h, w\)"):
        post_process_disparity(np.zeros((3, 4, 5)))
