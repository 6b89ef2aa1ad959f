"""The network's input-size contract, torch-free so that evaluation and the CLIs can read it without torch.

Why here: the export, evaluation, training defaults and the TF import all need the same two facts, and a copy of
either drifts.
"""

from __future__ import annotations

#: Six stride-2 levels (conv1 .. conv6 reach H/64) and skip concatenations: H and W must be multiples of 64.
SIZE_MULTIPLE = 64
#: (height, width) of the reference's KITTI test-time resize: the default network input.
DEFAULT_NET_SIZE = (384, 1280)
