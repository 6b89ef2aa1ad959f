"""`python -m benchmarks.int8_conv`: onnxruntime's int8 convolution (QDQ, fused into `QLinearConv` on the CPU
EP) by its number of input channels, the measurement behind `export.widen_layers.MIN_INPUT_CHANNELS` (the default
counts) and `export.band_qdq.BAND_CHANNEL_MULTIPLE` (`--channels 41,48 --baseline 41`).

One QDQ graph per input channel count (uint8 input, per-tensor int8 weights, a 3x3 convolution with 'SAME' pads
to `--out-channels` at `--height` x `--width`, uint8 output), random values; each row the median of `--runs`
runs after two untimed ones, all rows interleaved round by round (intra-op threads that do not spin, so the
idle sessions leave the cores to the timed one); the ratio is against `--baseline` input channels (4).
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from model.cli_common import OneLineArgumentParser

PROG = "benchmarks.int8_conv"
#: The input channel counts timed by default; the default baseline of the ratio column is MIN_INPUT_CHANNELS.
CHANNELS = (1, 2, 3, 4, 8, 16, 32)
BASELINE = 4


def qdq_conv(in_channels: int, out_channels: int, height: int, width: int) -> bytes:
    """The serialized QDQ model of one 3x3 convolution (module docstring), seeded by its channel counts."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(in_channels * 1000 + out_channels)
    weight = rng.integers(-100, 100, (out_channels, in_channels, 3, 3), dtype=np.int8)
    constants: dict[str, np.ndarray] = {
        "w": weight,
        "w_scale": np.array(0.01, np.float32),
        "w_zero": np.array(0, np.int8),
        "x_scale": np.array(0.02, np.float32),
        "x_zero": np.array(0, np.uint8),
        "y_scale": np.array(0.05, np.float32),
        "y_zero": np.array(0, np.uint8),
    }
    nodes = [
        helper.make_node("DequantizeLinear", ["x", "x_scale", "x_zero"], ["x_fp32"]),
        helper.make_node("DequantizeLinear", ["w", "w_scale", "w_zero"], ["w_fp32"]),
        helper.make_node("Conv", ["x_fp32", "w_fp32"], ["y_fp32"], pads=[1, 1, 1, 1]),
        helper.make_node("QuantizeLinear", ["y_fp32", "y_scale", "y_zero"], ["y"]),
    ]
    graph = helper.make_graph(
        nodes,
        "int8_conv",
        [helper.make_tensor_value_info("x", TensorProto.UINT8, [1, in_channels, height, width])],
        [helper.make_tensor_value_info("y", TensorProto.UINT8, [1, out_channels, height, width])],
        [numpy_helper.from_array(value, name) for name, value in constants.items()],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def measure(
    channel_counts: Sequence[int], out_channels: int, size: tuple[int, int], runs: int, threads: int
) -> dict[int, float]:
    """{input channels: median seconds} of each of `channel_counts` at `size` (H, W) over `runs` interleaved
    rounds."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    # without spinning: the idle sessions' threads would otherwise spin for a while after each run and take
    # the cores from the one being timed
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    height, width = size
    work: dict[int, Any] = {}
    for channels in channel_counts:
        session = ort.InferenceSession(
            qdq_conv(channels, out_channels, height, width), options, providers=["CPUExecutionProvider"]
        )
        feed = {"x": np.random.default_rng(channels).integers(0, 255, (1, channels, height, width), np.uint8)}
        for _ in range(2):
            session.run(None, feed)
        work[channels] = (session, feed)
    samples: dict[int, list[float]] = {channels: [] for channels in channel_counts}
    for _ in range(runs):
        for channels, (session, feed) in work.items():
            start = time.perf_counter()
            session.run(None, feed)
            samples[channels].append(time.perf_counter() - start)
    return {channels: statistics.median(times) for channels, times in samples.items()}


def format_table(
    figures: dict[int, float], baseline: int, out_channels: int, size: tuple[int, int], runs: int
) -> str:
    lines = [
        f"3x3 int8 convolution to {out_channels} channels at {size[0]}x{size[1]}, median of {runs} interleaved runs",
        f"{'in channels':>11s} {'median ms':>10s} {'vs ' + str(baseline):>8s}",
    ]
    for channels, seconds in figures.items():
        lines.append(f"{channels:11d} {seconds * 1e3:10.2f} {seconds / figures[baseline]:7.2f}x")
    return "\n".join(lines)


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(prog=PROG, description="int8 convolution time by input channel count.")
    parser.add_argument("--out-channels", type=int, default=32, help="output channels (32)")
    parser.add_argument("--height", type=int, default=384, help="rows (384, the network's)")
    parser.add_argument("--width", type=int, default=1280, help="columns (1280)")
    parser.add_argument("--runs", type=int, default=15, help="timed rounds (15)")
    parser.add_argument("--threads", type=int, default=2, help="intra-op threads (2)")
    parser.add_argument(
        "--channels",
        type=_counts,
        default=CHANNELS,
        help="input channel counts, comma-separated (1,2,3,4,8,16,32)",
    )
    parser.add_argument("--baseline", type=int, default=BASELINE, help="the ratio's input channel count (4)")
    return parser


def _counts(text: str) -> tuple[int, ...]:
    """`--channels`' comma-separated counts; ValueError (argparse's one-line error) for anything else."""
    return tuple(int(part) for part in text.split(","))


def main(argv: Sequence[str] | None = None) -> int:
    """0 when it ran, 2 for bad arguments (one line)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.out_channels, args.height, args.width, args.runs, args.threads, *args.channels) < 1:
        parser.error("--out-channels, --height, --width, --runs, --threads and --channels must be at least 1")
    if args.baseline not in args.channels:
        parser.error(f"--baseline {args.baseline} is not one of --channels")
    size = (args.height, args.width)
    figures = measure(args.channels, args.out_channels, size, args.runs, args.threads)
    sys.stdout.write(format_table(figures, args.baseline, args.out_channels, size, args.runs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
