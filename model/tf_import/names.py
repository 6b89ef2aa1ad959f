"""Names of the reference TF1 checkpoint variables for each parameter of our network (torch-free).

Rules (tests/data/golden/tf_checkpoint_variables.md): `monoResMatch/<Stage>/<layer>/<var>` with stages
Stem_Block / Disparity_Estimation / Disparity_Refinement; convs have `weights` [kh,kw,cin,cout] and `biases`,
deconvs `weights_transpose` [kh,kw,cout,cin] and `biases_transpose`; the heads' scopes are `dispK_lossK`;
`updispK` lives in the scope of `iconv(K-1)` and `upres2`/`upres1` in `r_iconv1`/`r_iconv0`.
Every TF weight maps to torch by `permute(3, 2, 0, 1)` (Conv2d and ConvTranspose2d alike).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

_STAGES = {"stem": "Stem_Block", "initial": "Disparity_Estimation", "refinement": "Disparity_Refinement"}
_DECONV_LAYERS = re.compile(r"^(up_conv1|up_conv2|upconv\d|updisp\d|r_upconv\d|upres\d)$")
#: TF -> torch weight layout, for both conv ([kh,kw,cin,cout]) and deconv ([kh,kw,cout,cin]) kernels.
TF_TO_TORCH_PERMUTATION = (3, 2, 0, 1)


def _tf_layer(layer: str) -> str:
    if m := re.fullmatch(r"disp(\d)", layer):
        return f"disp{m[1]}_loss{m[1]}"
    if m := re.fullmatch(r"updisp(\d)", layer):
        return f"iconv{int(m[1]) - 1}"
    if m := re.fullmatch(r"upres(\d)", layer):
        return f"r_iconv{int(m[1]) - 1}"
    return layer


def tf_variable_name(torch_key: str) -> str:
    """`initial.updisp6.weight` -> `monoResMatch/Disparity_Estimation/iconv5/weights_transpose`."""
    stage, layer, kind = torch_key.split(".")
    if stage not in _STAGES or kind not in ("weight", "bias"):
        raise KeyError(f"not a monoResMatch parameter: {torch_key!r}")
    suffix = "weights" if kind == "weight" else "biases"
    if _DECONV_LAYERS.match(layer):
        suffix += "_transpose"
    return f"monoResMatch/{_STAGES[stage]}/{_tf_layer(layer)}/{suffix}"


def tf_shape(torch_shape: Sequence[int]) -> tuple[int, ...]:
    """TF layout of a parameter shape: kernels undo `TF_TO_TORCH_PERMUTATION`, biases are unchanged."""
    if len(torch_shape) != len(TF_TO_TORCH_PERMUTATION):
        return tuple(torch_shape)
    shape = [0] * len(torch_shape)
    for torch_axis, tf_axis in enumerate(TF_TO_TORCH_PERMUTATION):
        shape[tf_axis] = torch_shape[torch_axis]
    return tuple(shape)


def tf_variable_rows(torch_shapes: Iterable[tuple[str, Sequence[int]]]) -> list[tuple[str, tuple[int, ...]]]:
    """(TF name, TF shape) for (torch key, torch shape) pairs, in the given order.

    Fed a network's `state_dict()` in order, this is the table of tf_checkpoint_variables.md row by row: our
    parameters are declared in the order the reference creates its variables.
    """
    return [(tf_variable_name(key), tf_shape(shape)) for key, shape in torch_shapes]


def read_variable_table(markdown: str) -> list[tuple[str, tuple[int, ...]]]:
    """The (TF name, TF shape) rows of tf_checkpoint_variables.md, in row order."""
    rows = re.findall(r"\|\s*(\d+)\s*\|\s*`([^`]+)`\s*\|\s*\[([0-9, ]+)\]", markdown)
    return [(name, tuple(int(v) for v in shape.split(","))) for _, name, shape in rows]
