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

With `uncertainty=True` (flip only) forward returns (disparity, uncertainty), the second (N, H, W) float32 also
in pixels of the input image: |d - fliplr(d_flip)|, where d is `refined[0]` of the image and d_flip that of its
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
nearest; 2.4 GMAC for a KITTI frame and 5.2 GMAC for 1920x1080, i.e. 1-2 % of the network's 243 GMAC at
384x1280 with flip (121 per pass); it grows with the input (~20 GMAC for 12 MP). Nearest
with src = floor(dst * in / out) is not mirror-symmetric for non-integer ratios, so the answer for fliplr(I)
is the mirror of the answer for I only up to that one-pixel sampling shift; the antialiased resize, identity
and integer enlargements are symmetric.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.postprocess import FlipBlend, arange, resize_disparity_to_input
from model.sizes import DEFAULT_NET_SIZE, SIZE_MULTIPLE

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


class DisparityGraph(nn.Module):
    """The exported graph around a monoResMatch network (see the module docstring).

    `network(x)` must take (B, 3, net_h, net_w) in [0, 1] and return an object whose `refined[0]` is the
    (B, 1, net_h, net_w) left disparity in pixels of the network input (`model.network.NetworkOutput`).
    """

    def __init__(
        self,
        network: nn.Module,
        net_size: tuple[int, int] = DEFAULT_NET_SIZE,
        flip: bool = True,
        uncertainty: bool = False,
    ) -> None:
        super().__init__()
        net_h, net_w = net_size
        if net_h <= 0 or net_w <= 0 or net_h % SIZE_MULTIPLE or net_w % SIZE_MULTIPLE:
            raise ValueError(f"net size must be positive multiples of {SIZE_MULTIPLE}, got {net_h}x{net_w}")
        if uncertainty and not flip:
            raise ValueError("the uncertainty is the disagreement of the flip pass: it needs flip=True")
        self.network = network
        self.net_size = (net_h, net_w)
        self.flip = flip
        self.uncertainty = uncertainty
        self.blend = FlipBlend(net_w)

    def forward(self, image: Tensor) -> Tensor | tuple[Tensor, Tensor]:
        """disparity (N, H, W), or (disparity, uncertainty) with `uncertainty=True` (module docstring)."""
        height, width = input_size(image, 1), input_size(image, 2)
        net_h, net_w = self.net_size
        x = image.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        x = resize_to_network(x, self.net_size)
        if not self.flip:
            disp_px = self.network(x).refined[0]
            return resize_disparity_to_input(disp_px, height, width, self.net_size)[:, 0]
        batch = torch.cat([x, torch.flip(x, dims=[3])], dim=0)
        refined = self.network(batch).refined[0].reshape(2, -1, 1, net_h, net_w)
        disp_px = resize_disparity_to_input(self.blend(refined[0], refined[1]), height, width, self.net_size)
        if not self.uncertainty:
            return disp_px[:, 0]
        disagreement = torch.abs(refined[0] - torch.flip(refined[1], dims=[3]))
        uncertainty_px = resize_disparity_to_input(disagreement, height, width, self.net_size)
        return disp_px[:, 0], uncertainty_px[:, 0]
