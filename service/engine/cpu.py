"""The CPU's class for int8 arithmetic, from its /proc/cpuinfo flags, and what it means for an int8 model.

Classes (`cpu_class`), best first: `amx` (AMX-INT8 tiles), `avx512_vnni`, `avx_vnni` (VNNI on 256-bit
registers), `avx512` (AVX-512BW, no VNNI), `avx2`, `other`. The first three multiply u8 x s8 into int32
exactly; without VNNI (`avx512`, `avx2`) oneDNN, under OpenVINO's CPU plugin, and onnxruntime's CPU EP sum pairs
of u8 x s8 products in a saturating 16-bit intermediate (`vpmaddubsw`), so the same int8 model answers differently
there, worse where activations and weights are large (docs/export.md has the figures). 7-bit weights on every
layer (NNCF's `overflow_fix=enable`, onnxruntime's `reduce_range`: a pair of products fits 16 bits) remove that
difference.

`int8_check` compares the class an int8 export was measured on (`mrm.int8_cpu_class`) with this CPU's; the
session refuses the one case in which the model's accuracy is known to be worse here (`Int8Check.refused`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from service.contract import META_INT8_CPU_CLASS, META_INT8_OVERFLOW_FIX, META_QUANTIZATION

#: Classes whose int8 dot products are exact (int32 accumulation, no 16-bit intermediate).
EXACT_INT8_CLASSES = ("amx", "avx512_vnni", "avx_vnni")
#: The flags that decide the class (and are printed beside the model name).
ISA_FLAGS = ("amx_int8", "amx_bf16", "avx512_vnni", "avx512_bf16", "avx_vnni", "avx512bw", "avx512f", "avx2")
#: `overflow_fix` value with which an int8 model is safe on every class (`export.quantize`).
OVERFLOW_FIX_ALL = "enable"


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo is absent: not Linux)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.partition(":")[2].split())
    return frozenset()


def _cpuinfo_field(name: str, cpuinfo: Path, missing: str) -> str:
    """The first `name : value` of /proc/cpuinfo (`missing` where absent)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return missing
    for line in text.splitlines():
        if line.startswith(name):
            return line.partition(":")[2].strip()
    return missing


def cpu_model_name(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """`model name` of /proc/cpuinfo ("unknown CPU" where absent)."""
    return _cpuinfo_field("model name", cpuinfo, "unknown CPU")


def cpu_vendor(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """`vendor_id` of /proc/cpuinfo: `GenuineIntel`, `AuthenticAMD`, ... ("unknown" where absent)."""
    return _cpuinfo_field("vendor_id", cpuinfo, "unknown")


def cpu_class(flags: frozenset[str]) -> str:
    """The int8 class of a CPU with `flags` (module docstring)."""
    if "amx_int8" in flags:
        return "amx"
    if "avx512_vnni" in flags:
        return "avx512_vnni"
    if "avx_vnni" in flags:
        return "avx_vnni"
    if "avx512bw" in flags:
        return "avx512"
    if "avx2" in flags:
        return "avx2"
    return "other"


def describe_cpu(flags: frozenset[str], cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """One line: model name, class and the ISA flags that matter, e.g.
    `Intel(R) Xeon(R) Processor; class amx (amx_int8 amx_bf16 avx512_vnni ...)`."""
    present = " ".join(flag for flag in ISA_FLAGS if flag in flags) or "none of " + " ".join(ISA_FLAGS)
    return f"{cpu_model_name(cpuinfo)}; class {cpu_class(flags)} ({present})"


@dataclass(frozen=True)
class Int8Check:
    """What this CPU's class means for an int8 model. `status`: `checked` (measured on this class),
    `equivalent` (another class with the same int8 arithmetic, or overflow_fix on every layer), `unrecorded`
    (an export that did not record its class), `worse` (measured with exact int8 dot products, this CPU has
    none: refused); `reason` says it in a sentence."""

    status: str
    checked_on: str | None
    here: str
    reason: str

    @property
    def refused(self) -> bool:
        return self.status == "worse"


def int8_check(checked_on: str | None, overflow_fix: str | None, flags: frozenset[str]) -> Int8Check:
    """The `Int8Check` of an int8 model measured on class `checked_on` (None: not recorded) quantized with
    `overflow_fix`, on a CPU with `flags`."""
    here = cpu_class(flags)
    if checked_on is None:
        reason = f"the int8 model does not record the CPU class its accuracy was measured on (here: {here})"
        return Int8Check("unrecorded", None, here, reason)
    if checked_on == here:
        return Int8Check(
            "checked", checked_on, here, f"int8 accuracy was measured on this CPU class ({here})"
        )
    exact_there, exact_here = checked_on in EXACT_INT8_CLASSES, here in EXACT_INT8_CLASSES
    if exact_there and not exact_here and overflow_fix != OVERFLOW_FIX_ALL:
        reason = (
            f"int8 accuracy was measured on {checked_on} (exact int8 dot products); this CPU ({here}) sums "
            f"them in saturating 16-bit and gives larger errors: re-export int8 on this machine, with "
            f"--int8-overflow-fix {OVERFLOW_FIX_ALL}, or serve the fp32 model"
        )
        return Int8Check("worse", checked_on, here, reason)
    if exact_there == exact_here:
        same = "computes the same int8 results"
    elif exact_here:
        same = "has exact int8 dot products, which can only lower the error"
    else:
        same = f"sums int8 products in 16 bits, which overflow_fix={OVERFLOW_FIX_ALL} keeps in range"
    return Int8Check(
        "equivalent",
        checked_on,
        here,
        f"int8 accuracy was measured on {checked_on}; this CPU ({here}) {same}",
    )


def model_int8_check(metadata: Mapping[str, str], flags: frozenset[str]) -> Int8Check | None:
    """`int8_check` of a model from its `mrm.*` metadata; None for a float model (no `mrm.quantization`)."""
    if META_QUANTIZATION not in metadata:
        return None
    return int8_check(metadata.get(META_INT8_CPU_CLASS), metadata.get(META_INT8_OVERFLOW_FIX), flags)
