"""`DisparityGraph`: everything from decoded pixels to the answer, as one exportable module.

forward(image (N, H, W, 3) uint8 RGB, any N/H/W) -> disparity (N, H, W) float32, in pixels of the input image:

1. to float in [0, 1] (x / 255), NCHW;
2. resize to the network size (net_h, net_w) with `resize_taps` (per axis: nearest, as the reference, unless the
   axis shrinks by more than `NEAREST_MAX_SHRINK`, then an antialiased bilinear (triangle) filter);
3. the network on [image, fliplr(image)] as one batch of 2N (or on the image alone when `flip=False`);
4. `refined[0]` blended with monodepth's ramp masks (`model.postprocess.FlipBlend`,
   docs/network.md#flip-post-processing);
5. bilinear back to (H, W) with half-pixel centres (cv2 INTER_LINEAR) and x W / net_w
   (docs/network.md#output-resize).

`UncertaintyGraph` (flip only) returns `DisparityAndUncertainty`: the same disparity and an uncertainty,
(N, H, W) float32 also in pixels of the input image: |d - fliplr(d_flip)|, where d is `refined[0]` of the image and d_flip that of its
mirror, at the network resolution and *before* the blend (the two maps the blend takes, not the blended one),
then resized and scaled exactly like the disparity (step 5). This is the "Post" baseline of Poggi et al., "On
the uncertainty of self-supervised monocular depth estimation" (CVPR 2020), as their `generate_maps.py`
computes it (`np.abs(pred_disp[:N] - pred_disp[N:, :, ::-1])` on the two halves of the flip batch, before
`batch_post_process_disparity`). Taken from it: which maps are differenced and that it is before the blend.
Not taken: they difference monodepth2's sigmoid disparities and save them without normalisation as 16-bit
PNGs; here the maps are the network's disparities in pixels, so the uncertainty is in pixels too. Why: the
mirror pass is already paid for by the blend, so this costs one subtraction and one resize.

The dynamic sizes are read from the input's shape as 0-d int64 tensors (`input_size`), so a traced export keeps
N, H and W symbolic; inside the network every shape is static (the network always sees (2N, 3, net_h, net_w)).

How the input resize differs from the reference test path. The reference nearest-resizes any image to 384x1280
(`tf.image.resize_nearest_neighbor`, src = floor(dst * in / out)). Here each axis is decided separately:

- enlarged or shrunk by at most 10 % (`NEAREST_MAX_SHRINK`): exactly the reference nearest (KITTI 375x1242, and
  the 640 columns of a 640x480 frame, which become 1280);
- shrunk by more: an antialiased bilinear (triangle) filter as PIL / torch `antialias=True`. The reference would
  keep every 2.8th row of a 1080-row frame and drop the rest, aliasing thin structures (poles, wires, fences);
  the filter averages them instead, so the network sees a slightly softer but alias-free image. The answers for
  such images therefore differ from the reference's (for the better, but not bit-for-bit); the training data
  (KITTI, enlarged by nearest) is unaffected.

The resize gathers taps built in the graph (`resize_taps`), one per output pixel for nearest (exact) and a
few for the filter, along the rows and then the columns; its cost is a small share of the network's. Nearest
with src = floor(dst * in / out) is not mirror-symmetric for non-integer ratios, so the answer for fliplr(I)
is the mirror of the answer for I only up to that one-pixel sampling shift; the antialiased resize, identity
and integer enlargements are symmetric.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import torch
from torch import Tensor, nn

from model.postprocess import FlipBlend, arange, resize_disparity_to_input
from model.sizes import DEFAULT_NET_SIZE, check_net_size
from service.contract import OUTPUT_NAME, UNCERTAINTY_NAME

#: Largest per-axis shrink factor (input size / network size) still resized by nearest neighbour like the
#: reference; axes that shrink more get the antialiased filter (see the module docstring).
NEAREST_MAX_SHRINK = 1.1


def input_size(image: Tensor, dim: int) -> Tensor:
    """`image.shape[dim]` as a 0-d int64 tensor that stays symbolic when the module is traced for export."""
    size = image.shape[dim]
    if isinstance(size, Tensor):  # torch.onnx (TorchScript) tracing records sizes as tensors
        return size
    return torch.scalar_tensor(size, dtype=torch.int64, device=image.device)


def resize_taps(in_size: Tensor, out_size: int) -> tuple[Tensor, Tensor]:
    """One axis's resampling as taps: (index (out_size, K) int64 in [0, in_size), weight (out_size, K) float32).

    Output i is sum_k weight[i, k] * input[index[i, k]]; `in_size` is a 0-d int64 tensor and K depends on it.

    - in_size <= NEAREST_MAX_SHRINK * out_size: nearest, K = 1, index floor(i * in / out) computed in integers
      (TF1 / torch `mode='nearest'`), weight 1, so the resize is exact.
    - otherwise: antialiased bilinear, the triangle filter of half-width s = in / out source pixels centred at
      c = (i + 0.5) s, normalised per row (PIL's BILINEAR reduce, torch `interpolate(..., antialias=True)`).
      The taps start at floor(max(c - s, 0)), K = ceil(2 s) + 2 covers the support; a tap past the last source
      pixel (or outside the support) weighs 0.

    Why taps and not an (out, in) matrix: its product costs `in` multiply-adds per output value (4.7 GFLOP
    for a KITTI frame to 384x1280), the taps K.
    """
    dst = torch.arange(out_size, device=in_size.device)
    scale = in_size.to(torch.float32) / float(out_size)
    antialiased = scale > NEAREST_MAX_SHRINK
    # Operands are >= 0, so trunc = floor; trunc exports as a plain Div (floor adds Less/Xor/Mod, which the
    # OpenVINO EP does not take: it would split the graph and run them on the CPU EP).
    nearest = torch.div(dst * in_size, out_size, rounding_mode="trunc").unsqueeze(1)  # (out, 1)
    # 2 out (c - s), the support's lower end in integers; clamped by a where (OpenVINO: not an int64 Clip)
    low = (2 * dst - 1) * in_size
    start = torch.div(torch.where(low > 0, low, 0), 2 * out_size, rounding_mode="trunc")
    support = torch.div(2 * in_size + out_size - 1, out_size, rounding_mode="trunc") + 2  # ceil(2 s) + 2
    taps = torch.where(antialiased, support, 1)
    source = start.unsqueeze(1) + arange(taps).unsqueeze(0)  # (out, K)
    centre = (dst.to(torch.float32) + 0.5) * scale
    distance = torch.abs(source.to(torch.float32) + 0.5 - centre.unsqueeze(1)) / scale
    inside = source < in_size
    triangle = torch.where(inside, torch.clamp(1.0 - distance, min=0.0), 0.0)
    filtered = triangle / torch.clamp(triangle.sum(dim=1, keepdim=True), min=1e-12)
    index = torch.where(antialiased, torch.where(inside, source, in_size - 1), nearest)
    weight = torch.where(antialiased, filtered, 1.0)
    return index, weight


def _resample(x: Tensor, dim: int, taps: tuple[Tensor, Tensor]) -> Tensor:
    """(N, C, H, W) -> the same with axis `dim` (2 or 3) resampled by `resize_taps`' (index, weight)."""
    index, weight = taps
    out_size = index.shape[0]
    gathered = torch.index_select(x, dim, index.reshape(-1)).unflatten(dim, (out_size, -1))  # K after dim
    return (gathered * (weight.unsqueeze(-1) if dim == 2 else weight)).sum(dim=dim + 1)


def resize_to_network(image: Tensor, net_size: tuple[int, int]) -> Tensor:
    """(N, C, H, W) float -> (N, C, net_h, net_w) with `resize_taps` on each axis (rows, then columns)."""
    # Both sizes read from the input: the tracer records the size of the rows' result as a constant.
    rows = _resample(image, 2, resize_taps(input_size(image, 2), net_size[0]))
    return _resample(rows, 3, resize_taps(input_size(image, 3), net_size[1]))


def network_input(image: Tensor, net_size: tuple[int, int]) -> Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, net_h, net_w) float32 in [0, 1]: steps 1-2 of the module docstring."""
    return resize_to_network(image.permute(0, 3, 1, 2).to(torch.float32) / 255.0, net_size)


class DisparityAndUncertainty(NamedTuple):
    """`UncertaintyGraph`'s answer: both (N, H, W) float32 in pixels of the input image."""

    disparity: Tensor
    uncertainty: Tensor


class _GraphBody(nn.Module):
    """The pixels -> disparity steps 1-5 shared by both graphs (see the module docstring)."""

    def __init__(self, network: nn.Module, net_size: tuple[int, int], flip: bool) -> None:
        super().__init__()
        self.network = network
        self.net_size = check_net_size(net_size)
        self.flip = flip
        self.blend = FlipBlend(self.net_size[1])

    def _disparity(self, image: Tensor) -> tuple[Tensor, Tensor | None]:
        """(disparity (N, H, W) px of the input, the two flip halves' `refined[0]` (2, N, 1, net_h, net_w) px
        of the network input, or None without flip)."""
        height, width = input_size(image, 1), input_size(image, 2)
        net_h, net_w = self.net_size
        x = network_input(image, self.net_size)
        if not self.flip:
            disp_px = self.network(x).refined[0]
            return resize_disparity_to_input(disp_px, height, width, self.net_size)[:, 0], None
        batch = torch.cat([x, torch.flip(x, dims=[3])], dim=0)
        refined = self.network(batch).refined[0].reshape(2, -1, 1, net_h, net_w)
        disp_px = resize_disparity_to_input(self.blend(refined[0], refined[1]), height, width, self.net_size)
        return disp_px[:, 0], refined


class DisparityGraph(_GraphBody):
    """The exported graph around a monoResMatch network (see the module docstring): image -> disparity.

    `network(x)` must take (B, 3, net_h, net_w) in [0, 1] and return an object whose `refined[0]` is the
    (B, 1, net_h, net_w) left disparity in pixels of the network input (`model.network.NetworkOutput`).
    ValueError for a net size that is not positive multiples of `model.sizes.SIZE_MULTIPLE`.
    """

    #: the graph outputs, in the order forward returns them (`service.contract`)
    outputs: ClassVar[tuple[str, ...]] = (OUTPUT_NAME,)

    def __init__(
        self, network: nn.Module, net_size: tuple[int, int] = DEFAULT_NET_SIZE, flip: bool = True
    ) -> None:
        super().__init__(network, net_size, flip)

    def forward(self, image: Tensor) -> Tensor:
        """(N, H, W, 3) uint8 -> disparity (N, H, W) float32 px of the input."""
        return self._disparity(image)[0]


class UncertaintyGraph(_GraphBody):
    """`DisparityGraph` with flip and the flip pass's disagreement as a second output (module docstring)."""

    outputs: ClassVar[tuple[str, ...]] = (OUTPUT_NAME, UNCERTAINTY_NAME)

    def __init__(self, network: nn.Module, net_size: tuple[int, int] = DEFAULT_NET_SIZE) -> None:
        super().__init__(network, net_size, flip=True)

    def forward(self, image: Tensor) -> DisparityAndUncertainty:
        """(N, H, W, 3) uint8 -> `DisparityAndUncertainty` (N, H, W) float32 px of the input."""
        disp_px, refined = self._disparity(image)
        assert refined is not None  # flip is always on here
        height, width = input_size(image, 1), input_size(image, 2)
        disagreement = torch.abs(refined[0] - torch.flip(refined[1], dims=[3]))
        uncertainty_px = resize_disparity_to_input(disagreement, height, width, self.net_size)
        return DisparityAndUncertainty(disp_px, uncertainty_px[:, 0])
