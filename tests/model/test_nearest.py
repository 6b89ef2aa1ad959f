"""`model.nearest`: the source indices and the resize of TF1's legacy / torch's 'nearest', bit-exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model.nearest import nearest_indices, resize_nearest

H0, W0 = 375, 1242  # the KITTI 2015 sample pair's size


def test_nearest_indices_match_hand_values_and_torch() -> None:
    # floor(dst * in / out): 383 * 375/384 = 374.02, 200 * 375/384 = 195.31, 1279 * 1242/1280 = 1241.03
    rows, cols = nearest_indices(H0, 384), nearest_indices(W0, 1280)
    assert (rows[0], rows[200], rows[383]) == (0, 195, 374)
    assert (cols[100], cols[1000], cols[1279]) == (97, 970, 1241)
    for size_in, size_out in ((H0, 384), (W0, 1280), (2048, 1024), (819, 512), (W0, 640), (300, 512)):
        ref = F.interpolate(torch.arange(size_in, dtype=torch.float32).view(1, 1, 1, -1), (1, size_out))
        np.testing.assert_array_equal(nearest_indices(size_in, size_out), ref.view(-1).long().numpy())


@pytest.mark.parametrize(("n_in", "n_out"), [(375, 384), (1242, 1280), (370, 384), (1224, 1280), (1024, 640)])
def test_nearest_indices_match_torch_nearest(n_in: int, n_out: int) -> None:
    # The reference's input resize (TF1 nearest) picks floor(dst * in / out) like torch's 'nearest'.
    ramp = torch.arange(n_in, dtype=torch.float64).reshape(1, 1, 1, n_in)
    expected = F.interpolate(ramp, size=(1, n_out), mode="nearest").flatten().long().tolist()
    assert nearest_indices(n_in, n_out).tolist() == expected


@pytest.mark.parametrize("shape", [(H0, W0), (H0, W0, 3), (97, 333, 2)])
def test_resize_nearest_equals_torch_nearest(shape: tuple[int, ...]) -> None:
    values = np.random.default_rng(0).integers(0, 65535, shape).astype(np.uint16)
    out = resize_nearest(values, (384, 1280))
    assert out.dtype == np.uint16 and out.shape == (384, 1280, *shape[2:])
    x = torch.from_numpy(values.astype(np.float32)).reshape(1, shape[0], shape[1], -1).permute(0, 3, 1, 2)
    ref = F.interpolate(x, (384, 1280), mode="nearest").permute(0, 2, 3, 1).reshape(out.shape)
    np.testing.assert_array_equal(out, ref.numpy().astype(np.uint16))
