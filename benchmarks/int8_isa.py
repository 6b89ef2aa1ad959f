"""`python -m benchmarks.int8_isa --model FP32 --models-int8 A [B ...]`: int8 error on this CPU and on lesser ISAs.

The error of each int8 model against the fp32 export (onnxruntime's CPU EP, float32) on held-out frames
(`--images`, default those of `benchmarks.int8`), per pixel as `export.quantize.relative_errors` (the export's
own metric): the mean over all frames and the worst frame's mean. Each `--caps` entry runs in a process of its
own with oneDNN's `ONEDNN_MAX_CPU_ISA` set to it (`none`: unset), which OpenVINO's CPU plugin honours: its
kernels then are those of that ISA (`python -m benchmarks.profile` shows their names). Why: int8 answers
differ between CPU classes (`service.engine.cpu`), and this reaches the lesser classes from a better machine:
`AVX512_CORE` is a Skylake-SP (AVX-512BW, no VNNI: u8 x s8 pairs summed in saturating 16 bits),
`AVX512_CORE_VNNI` a Cascade Lake, `AVX2` a CPU without AVX-512. A capped process runs with the precision hint
such a CPU resolves to (f32, as none of them has bf16), the uncapped one with the service's (`auto`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from model.cli_common import CliError, OneLineArgumentParser

PROG = "python -m benchmarks.int8_isa"
#: Cap -> the precision hint a CPU of that ISA resolves `auto` to.
CAP_PRECISION = {"none": "auto", "AVX512_CORE_BF16": "bf16", "AVX512_CORE_VNNI": "f32", "AVX512_CORE": "f32"}
CAP_PRECISION.update({"AVX2_VNNI": "f32", "AVX2": "f32"})


def _references(model: Path, images: list[Path], folder: Path) -> None:
    """The fp32 CPU EP disparity of each image, saved as `folder/<index>.npy`."""
    from service.engine.session import SessionConfig, load_session

    session = load_session(model, SessionConfig(provider="cpu"))
    for index, path in enumerate(images):
        np.save(folder / f"{index}.npy", session.predict(_read(path)))


def _read(path: Path) -> np.ndarray:
    from export.frames import read_rgb

    return read_rgb(path)


def worker(models: list[Path], images: list[Path], folder: Path, precision: str) -> dict[str, dict[str, Any]]:
    """{model: {mean, worst}} of each int8 model against the references in `folder`, in this process."""
    from export.quantize import relative_errors
    from service.engine.session import SessionConfig, load_session

    config = SessionConfig(provider="openvino", precision=precision)  # type: ignore[arg-type]
    result: dict[str, dict[str, Any]] = {}
    for model in models:
        session = load_session(model, config)
        per_image = [
            relative_errors(np.load(folder / f"{index}.npy"), session.predict(_read(path)))
            for index, path in enumerate(images)
        ]
        result[str(model)] = {
            "mean": float(np.concatenate(per_image).mean()),
            "worst": max(float(rel.mean()) for rel in per_image),
            "precision": session.precision,
        }
    return result


def _run_cap(cap: str, models: list[Path], images: list[Path], folder: Path) -> dict[str, dict[str, Any]]:
    """`worker` in a child process with ONEDNN_MAX_CPU_ISA=`cap` (unset for `none`)."""
    env = {k: v for k, v in os.environ.items() if k != "ONEDNN_MAX_CPU_ISA"}
    if cap != "none":
        env["ONEDNN_MAX_CPU_ISA"] = cap
    spec: dict[str, Any] = {"models": [str(m) for m in models], "images": [str(i) for i in images]}
    spec.update(folder=str(folder), precision=CAP_PRECISION[cap])
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.int8_isa", "--worker", json.dumps(spec)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise CliError(f"cap {cap}: {' '.join(done.stderr.split())[-300:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _format(rows: dict[str, dict[str, dict[str, Any]]]) -> str:
    lines = [f"{'cap':<18} {'model':<36} {'precision':<10} {'mean rel':>9} {'worst frame':>11}"]
    for cap, by_model in rows.items():
        for model, row in by_model.items():
            lines.append(
                f"{cap:<18} {Path(model).name:<36} {row['precision']!s:<10} {row['mean']:9.3%} {row['worst']:11.3%}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from benchmarks.int8 import DEFAULT_IMAGES

    parser = OneLineArgumentParser(prog=PROG, description="int8 error on this CPU and under oneDNN ISA caps.")
    parser.add_argument("--model", type=Path, help="the fp32 export (the reference)")
    parser.add_argument("--models-int8", type=Path, nargs="+", help="int8 exports of the same weights")
    parser.add_argument(
        "--images", type=Path, nargs="+", default=list(DEFAULT_IMAGES), help="held-out frames"
    )
    parser.add_argument(
        "--caps", default="none,AVX512_CORE", help=f"comma-separated, of {', '.join(CAP_PRECISION)}"
    )
    parser.add_argument("--json-out", type=Path, help="also write the table as JSON")
    parser.add_argument("--worker", help=argparse_hidden())
    args = parser.parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        paths = [Path(m) for m in spec["models"]]
        images = [Path(i) for i in spec["images"]]
        sys.stdout.write(json.dumps(worker(paths, images, Path(spec["folder"]), spec["precision"])) + "\n")
        return 0
    try:
        caps = args.caps.split(",")
        unknown = [cap for cap in caps if cap not in CAP_PRECISION]
        if unknown or args.model is None or not args.models_int8:
            raise CliError(
                f"need --model, --models-int8 and caps of {', '.join(CAP_PRECISION)} (got {unknown})"
            )
        missing = [p for p in (args.model, *args.models_int8, *args.images) if not p.is_file()]
        if missing:
            raise CliError(f"not found: {missing[0]}")
        with tempfile.TemporaryDirectory(prefix="mrm-int8-isa-") as folder:
            _references(args.model, args.images, Path(folder))
            rows = {cap: _run_cap(cap, args.models_int8, args.images, Path(folder)) for cap in caps}
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code
    sys.stdout.write(_format(rows) + "\n")
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


def argparse_hidden() -> str:
    """argparse's marker for an option left out of --help (the worker's internal entry)."""
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    sys.exit(main())
