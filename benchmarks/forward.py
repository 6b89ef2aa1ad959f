"""CPU forward benchmark of the torch network: `python -m benchmarks.forward` prints a markdown table.

Batch 1 at `model.sizes.DEFAULT_NET_SIZE` (384x1280, the KITTI test resolution) by default. Each configuration gets `warmup` untimed passes
(oneDNN builds its primitives on the first call), then `runs` timed passes under `torch.no_grad()`; the table
reports the median and the minimum. The FLOP count comes from `torch.utils.flop_counter.FlopCounterMode` on
the meta device (convolutions and transposed convolutions, 1 multiply-add = 2 FLOP; the correlation, warps
and element-wise ops are not counted).

Configurations, all in one process on the same network and input:
- `fp32`: the reference row, with `threads` intra-op threads (default: torch's current setting);
- `fp32, 1 thread`: the same on one thread, so the ratio shows what the extra cores buy;
- `fp32 channels_last`: weights and input in NHWC memory format, the layout oneDNN prefers, as a cheap
  candidate optimisation; the largest |difference| of `refined[0]` against fp32 (pixels) shows it is the
  same computation.
The ratio column is (fp32 median) / (row median): > 1 is faster than the fp32 reference. (bf16 autocast is
not a row: the warp then builds its sample positions in bf16, where W - 1 = 639 rounds to 640, and the
gather goes out of bounds.)
"""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from model.cli_common import OneLineArgumentParser
from model.network import MonoResMatch, build_model
from model.sizes import DEFAULT_NET_SIZE, SIZE_MULTIPLE, check_net_size

PROG = "python -m benchmarks.forward"


@dataclass(frozen=True)
class BenchRow:
    """One configuration's timings (seconds per batch-1 forward pass)."""

    config: str
    threads: int
    median_s: float
    min_s: float
    gflop: float  # per pass, FlopCounterMode
    speedup: float  # fp32 reference median / this median
    max_abs_diff_px: float  # max |refined[0] - fp32 refined[0]|, pixels of the network input


@dataclass(frozen=True)
class _Config:
    name: str
    threads: int
    channels_last: bool


def count_gflop(height: int, width: int) -> float:
    """GFLOP of one batch-1 forward pass at height x width, counted on the meta device (no compute)."""
    with torch.device("meta"):
        net = build_model().eval()
        image = torch.empty(1, 3, height, width)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        net(image)
    return counter.get_total_flops() / 1e9


@contextlib.contextmanager
def _num_threads(threads: int) -> Iterator[None]:
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _forward(net: MonoResMatch, image: Tensor) -> Tensor:
    """refined[0], contiguous (B, 1, H, W)."""
    with torch.no_grad():
        return net(image).refined[0].contiguous()


def _time_config(
    net: MonoResMatch, image: Tensor, config: _Config, runs: int, warmup: int, progress: tqdm
) -> tuple[list[float], Tensor]:
    """Wall-clock seconds of `runs` timed passes after `warmup` untimed ones, and the last output."""
    times: list[float] = []
    memory_format = torch.channels_last if config.channels_last else torch.contiguous_format
    # Module.to accepts memory_format (converts 4-D parameters in place); torch's stubs omit the keyword
    net = net.to(memory_format=memory_format)  # type: ignore[call-overload]
    image = image.contiguous(memory_format=memory_format)
    with _num_threads(config.threads):
        out = _forward(net, image)
        for _ in range(warmup - 1):
            out = _forward(net, image)
        progress.update(warmup)
        for _ in range(runs):
            start = time.perf_counter()
            out = _forward(net, image)
            times.append(time.perf_counter() - start)
            progress.update(1)
    return times, out


def run_forward_benchmark(
    height: int = DEFAULT_NET_SIZE[0],
    width: int = DEFAULT_NET_SIZE[1],
    runs: int = 5,
    threads: int | None = None,
    warmup: int = 1,
) -> list[BenchRow]:
    """Time the default network (random Xavier init, fixed seed) on a fixed random image; rows as above.

    `threads` defaults to `torch.get_num_threads()`; the 1-thread row is left out when that is already 1.
    """
    check_net_size((height, width))
    if runs < 1 or warmup < 1:
        raise ValueError(f"runs and warmup must be >= 1; got runs={runs}, warmup={warmup}")
    threads = threads or torch.get_num_threads()
    configs = [_Config("fp32", threads, channels_last=False)]
    if threads > 1:
        configs.append(_Config("fp32, 1 thread", 1, channels_last=False))
    configs.append(_Config("fp32 channels_last", threads, channels_last=True))

    gflop = count_gflop(height, width)
    torch.manual_seed(0)
    net = build_model().eval()
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    results: list[tuple[_Config, list[float], Tensor]] = []
    with tqdm(total=len(configs) * (runs + warmup), desc="forward passes", file=sys.stderr) as progress:
        for config in configs:
            times, out = _time_config(net, image, config, runs, warmup, progress)
            results.append((config, times, out))

    reference_median = statistics.median(results[0][1])
    reference_out = results[0][2]
    return [
        BenchRow(
            config=config.name,
            threads=config.threads,
            median_s=statistics.median(times),
            min_s=min(times),
            gflop=gflop,
            speedup=reference_median / statistics.median(times),
            max_abs_diff_px=float((out - reference_out).abs().max()),
        )
        for config, times, out in results
    ]


def _cpu_name() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _load_average() -> str:
    """1-minute load average at formatting time (other processes skew the timings), or 'n/a'."""
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "n/a"


def format_table(rows: Sequence[BenchRow], height: int, width: int, runs: int) -> str:
    """Markdown table of `rows` with a two-line header naming the input, torch, the CPU and the FLOPs."""
    lines = [
        f"monoResMatch torch forward, batch 1, 3x{height}x{width}, median/min of {runs} runs; "
        f"torch {torch.__version__}, {_cpu_name()}",
        f"FLOPs per pass: {rows[0].gflop:.1f} GFLOP (FlopCounterMode: conv + deconv; 1 MAC = 2 FLOP); "
        f"{os.cpu_count()} CPUs, load average {_load_average()}",
        "",
        "| config | threads | median (s) | min (s) | GFLOP/s | vs fp32 | max abs diff vs fp32 (px) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row.config} | {row.threads} | {row.median_s:.3f} | {row.min_s:.3f} | "
            f"{row.gflop / row.median_s:.1f} | {row.speedup:.2f}x | {row.max_abs_diff_px:.3g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0] if __doc__ else None)
    height, width = DEFAULT_NET_SIZE
    multiple = f"multiple of {SIZE_MULTIPLE}"
    parser.add_argument(
        "--height", type=int, default=height, help=f"input height, {multiple} (default {height})"
    )
    parser.add_argument("--width", type=int, default=width, help=f"input width, {multiple} (default {width})")
    parser.add_argument("--runs", type=int, default=5, help="timed passes per configuration (default 5)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed passes per configuration (default 1)")
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: torch's)")
    args = parser.parse_args(argv)
    try:
        check_net_size((args.height, args.width))
    except ValueError as exc:
        parser.error(f"--height and --width: {exc}")
    if args.runs < 1 or args.warmup < 1 or (args.threads is not None and args.threads < 1):
        parser.error("--runs, --warmup and --threads must be >= 1")
    rows = run_forward_benchmark(args.height, args.width, args.runs, args.threads, args.warmup)
    sys.stdout.write(format_table(rows, args.height, args.width, args.runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
