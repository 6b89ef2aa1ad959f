"""The network's input-size contract, torch-free so that evaluation and the CLIs can read it without torch.

Why here: the export, evaluation, training defaults and the TF import all need the same two facts, and a copy of
either drifts.
"""

from __future__ import annotations

#: Six stride-2 levels (conv1 .. conv6 reach H/64) and skip concatenations: H and W must be multiples of 64.
SIZE_MULTIPLE = 64
#: (height, width) of the reference's KITTI test-time resize: the default network input.
DEFAULT_NET_SIZE = (384, 1280)


def check_net_size(net_size: tuple[int, int]) -> tuple[int, int]:
    """`net_size` (height, width) as ints; ValueError (one line, with the values) unless both are positive
    multiples of SIZE_MULTIPLE."""
    net_h, net_w = int(net_size[0]), int(net_size[1])
    if net_h <= 0 or net_w <= 0 or net_h % SIZE_MULTIPLE or net_w % SIZE_MULTIPLE:
        raise ValueError(f"net size must be positive multiples of {SIZE_MULTIPLE}, got {net_h}x{net_w}")
    return net_h, net_w
