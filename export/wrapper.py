"""`DisparityGraph`: everything from decoded pixels to the answer, as one exportable module.

forward(image (N, H, W, 3) uint8 RGB, any N/H/W) -> disparity (N, H, W) float32, in pixels of the input image:

1. to float in [0, 1] (x / 255), NCHW;
2. resize to the network size (net_h, net_w) with `resize_weights` (per axis: nearest, as the reference, unless the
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

The resize is a product with two (out, in) weight matrices built in the graph (`resize_weights`): exact for
nearest; its cost grows with the input's size, a small share of the network's at camera sizes. Nearest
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


def resize_weights(in_size: Tensor, out_size: int) -> Tensor:
    """(out_size, in_size) float32 resampling matrix for one axis; `in_size` is a 0-d int64 tensor.

    - in_size <= NEAREST_MAX_SHRINK * out_size: nearest, row i selects source index floor(i * in / out), computed
      in integers (TF1 / torch `mode='nearest'`); the product with this matrix is exact.
    - otherwise: antialiased bilinear, the triangle filter of half-width s = in / out source pixels centred at
      (i + 0.5) s, normalised per row (PIL's BILINEAR reduce, torch `interpolate(..., antialias=True)`).
    """
    src = arange(in_size)
    dst = torch.arange(out_size, device=in_size.device)
    # Operands are >= 0, so trunc = floor; trunc exports as a plain Div (floor adds Less/Xor/Mod, which the
    # OpenVINO EP does not take: it would split the graph and run them on the CPU EP).
    nearest_src = torch.div(dst * in_size, out_size, rounding_mode="trunc")
    nearest = (src.unsqueeze(0) == nearest_src.unsqueeze(1)).to(torch.float32)
    scale = in_size.to(torch.float32) / float(out_size)
    centre = (dst.to(torch.float32) + 0.5) * scale
    distance = torch.abs(src.to(torch.float32).unsqueeze(0) + 0.5 - centre.unsqueeze(1)) / scale
    triangle = torch.clamp(1.0 - distance, min=0.0)
    antialiased = triangle / torch.clamp(triangle.sum(dim=1, keepdim=True), min=1e-12)
    return torch.where(scale > NEAREST_MAX_SHRINK, antialiased, nearest)


def resize_to_network(image: Tensor, net_size: tuple[int, int]) -> Tensor:
    """(N, C, H, W) float -> (N, C, net_h, net_w) with `resize_weights` on each axis (rows, then columns)."""
    rows = resize_weights(input_size(image, 2), net_size[0])  # (net_h, H)
    cols = resize_weights(input_size(image, 3), net_size[1])  # (net_w, W)
    return torch.matmul(torch.matmul(rows, image), cols.transpose(0, 1))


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
        x = image.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        x = resize_to_network(x, self.net_size)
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
