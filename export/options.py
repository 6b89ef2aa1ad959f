"""The export's option values, torch-free so that `mrm-export --help` and its argument checks import no torch."""

from __future__ import annotations

from typing import Literal

#: How the deconvolutions are written into the graph (`export.onnx_export`); all compute the same function:
#: `ConvTranspose`, one 3x3 conv + DepthToSpace (`export.subpixel`), s*s 2x2 convs interleaved
#: (`export.polyphase`).
Deconv = Literal["transposed", "subpixel", "polyphase"]
DECONV_FORMS: tuple[Deconv, ...] = ("transposed", "subpixel", "polyphase")


def resolve_deconv(deconv: str, int8_backend: str | None) -> Deconv:
    """`deconv` (`auto` or one of DECONV_FORMS) with `auto` resolved for the model being written:
    `polyphase` where it runs on onnxruntime's CPU EP (an int8 model of `int8_backend="onnxruntime"`, or an
    fp32 model, `int8_backend=None`, where the OpenVINO EP cannot run), else `transposed`. Why: that is the
    faster form on each runtime as measured (docs/export.md#polyphase-deconvolutions): the CPU EP runs
    `ConvTranspose` in fp32 at about half its convolution rate and quantizes only the polyphase convolutions,
    while OpenVINO's own deconvolution kernel beats the interleave. ValueError for an unknown value."""
    if deconv != "auto":
        if deconv not in DECONV_FORMS:
            raise ValueError(f"the deconvolution form must be auto or one of {', '.join(DECONV_FORMS)}")
        return deconv
    if int8_backend is not None:
        return "polyphase" if int8_backend == "onnxruntime" else "transposed"
    from service.engine.openvino import unavailable_reason

    return "transposed" if unavailable_reason() is None else "polyphase"
