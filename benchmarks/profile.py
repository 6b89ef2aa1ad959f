"""Where the served graph's time goes: `python -m benchmarks.profile --model M [--runs 5]`.

Prints OpenVINO's per-node performance counters (`PERF_COUNT`), averaged over `--runs` inferences after
`--warmup`, summed two ways: by executed kernel type (`Convolution`, `Transpose`, `Reorder`, ...; with the
kernel's implementation, e.g. `brgconv_avx512_amx_I8`) and by network stage (`STAGES`). The rows of each table
sum to the total of the counters; beside it the median wall time of one inference, the runtime's overhead
outside the nodes being the difference.

Route: the model runs on the `openvino` runtime directly (`Core.compile_model` with `PERF_COUNT: YES`, then
`InferRequest.get_profiling_info()`), not through onnxruntime: the OpenVINO plugin EP accepts `PERF_COUNT` in
its `load_config` but exposes no per-node counters (onnxruntime's own profiler sees one node, the whole EP).
The configuration is the service's (`service.engine.openvino.provider_options`): one stream, `--threads`
threads, the precision hint (`auto`: bf16 where the CPU runs it natively), batch 1 and H, W dynamic. An int8
model (the `EPContext` wrapper of `export.quantize`) is profiled through the IR it names; an fp32 ONNX is read
as it is. The input is `--image` (default: the packaged KITTI verification frame) at its own size.

Stages come from the node names, which are the exporter's module paths (`/network/initial/conv3/Conv`), and, for
the refinement's unscoped ops (`/network/refinement/Gather_2`), from the graph: the correlation is what is
reachable from the outputs of its two feature convs `c_conv1a` / `c_conv1b` up to `r_conv1_1`; the other
unscoped refinement ops are the two warps. Ops outside `/network/` are pre-processing when the network depends
on them, else post-processing. Nodes that OpenVINO inserts (reorders, precision converts) carry names of their
own; they are matched to the original node their name starts with, else counted as `inserted by OpenVINO`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.cli_common import CliError, OneLineArgumentParser, setup_logging

PROG = "python -m benchmarks.profile"
#: Stage rows, in network order.
STAGES = (
    "pre-processing",
    "stem",
    "initial estimator",
    "warps",
    "correlation",
    "refinement",
    "post-processing",
    "inserted by OpenVINO",
)
#: Module-path prefixes of the scoped stages.
_PREFIXES = (
    ("/network/stem/", "stem"),
    ("/network/initial/", "initial estimator"),
)
_REFINEMENT = "/network/refinement/"
_CORRELATION_CONVS = ("c_conv1a", "c_conv1b")
_CORRELATION_END = "r_conv1_1"


@dataclass(frozen=True)
class Profile:
    """Mean milliseconds per inference: per (stage), per (kernel type), and their total; wall time."""

    model: str
    precision: str
    threads: int
    runs: int
    image_shape: tuple[int, ...]
    by_stage_ms: dict[str, float]
    by_type_ms: dict[str, float]
    total_ms: float
    wall_median_ms: float
    wall_min_ms: float
    wall_max_ms: float


def _module_scope(name: str) -> str | None:
    """The module directly under `/network/refinement/` that a node name is in (None: unscoped)."""
    rest = name[len(_REFINEMENT) :]
    head, sep, _ = rest.partition("/")
    return head if sep else None


def _scoped_stage(name: str) -> str | None:
    """The stage of a node from its name alone (None: an unscoped refinement node, or outside the network)."""
    for prefix, stage in _PREFIXES:
        if name.startswith(prefix):
            return stage
    if name.startswith(_REFINEMENT):
        scope = _module_scope(name)
        if scope in _CORRELATION_CONVS:
            return "correlation"
        return "refinement" if scope is not None else None
    return None


def _graph(model: Any) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """(consumers, producers) by friendly name of an `openvino.Model`'s ops."""
    consumers: dict[str, list[str]] = defaultdict(list)
    producers: dict[str, list[str]] = defaultdict(list)
    for op in model.get_ops():
        name = op.get_friendly_name()
        for value in op.inputs():
            source = value.get_source_output().get_node().get_friendly_name()
            consumers[source].append(name)
            producers[name].append(source)
    return consumers, producers


def _reach(start: Iterable[str], edges: Mapping[str, list[str]], allowed: Any) -> set[str]:
    """Names reachable from `start` along `edges`, through names for which `allowed(name)` is true."""
    seen: set[str] = set()
    todo = [n for s in start for n in edges.get(s, []) if allowed(n)]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo.extend(n for n in edges.get(name, []) if allowed(n) and n not in seen)
    return seen


def stage_map(model: Any) -> dict[str, str]:
    """Stage (one of STAGES) of every op of an `openvino.Model`, by friendly name (module docstring)."""
    names = [op.get_friendly_name() for op in model.get_ops()]
    consumers, producers = _graph(model)
    stages = {name: stage for name in names if (stage := _scoped_stage(name)) is not None}

    def unscoped_refinement(name: str) -> bool:
        return name.startswith(_REFINEMENT) and name not in stages

    seeds = [n for n, s in stages.items() if s == "correlation"]
    correlation = _reach(seeds, consumers, unscoped_refinement)
    network = [n for n in names if n.startswith("/network/")]
    pre = _reach(network, producers, lambda n: not n.startswith("/network/"))
    for name in names:
        if name in stages or not name.startswith("/"):
            continue
        if name.startswith(_REFINEMENT):
            stages[name] = "correlation" if name in correlation else "warps"
        else:
            stages[name] = "pre-processing" if name in pre else "post-processing"
    for (
        name
    ) in names:  # renamed by a transformation (`ConvolutionBackpropData_123`): its first named consumer's
        if name not in stages:
            stages[name] = _nearest_stage(name, consumers, stages)
    return stages


def _nearest_stage(name: str, consumers: Mapping[str, list[str]], stages: Mapping[str, str]) -> str:
    """The stage of the first exporter-named op downstream of `name` (breadth first), else post-processing."""
    seen = {name}
    frontier = [name]
    while frontier:
        following = [n for f in frontier for n in consumers.get(f, []) if n not in seen]
        for candidate in following:
            if candidate.startswith("/") and candidate in stages:
                return stages[candidate]
        seen.update(following)
        frontier = following
    return "post-processing"


def stage_of(node_name: str, stages: Mapping[str, str], by_length: Sequence[str]) -> str:
    """The stage of a profiled node: its own, else that of the longest original name it starts with."""
    if node_name in stages:
        return stages[node_name]
    for name in by_length:
        if node_name.startswith(name):
            return stages[name]
    return "inserted by OpenVINO"


def ir_of(model: Path) -> Path:
    """The file OpenVINO reads for `model`: the IR an int8 EPContext wrapper names, else `model` itself."""
    import onnx

    proto = onnx.load(str(model), load_external_data=False)
    nodes = list(proto.graph.node)
    if len(nodes) == 1 and nodes[0].op_type == "EPContext":
        attributes = {a.name: a for a in nodes[0].attribute}
        return model.parent / attributes["ep_cache_context"].s.decode()
    return model


def _compile(model: Path, precision: str, threads: int) -> tuple[Any, Any]:
    """(openvino.Model, CompiledModel) of `model` as the service configures it, with PERF_COUNT on."""
    import openvino as ov

    from service.contract import INPUT_NAME
    from service.engine.openvino import MAX_SIDE

    core = ov.Core()
    ov_model = core.read_model(str(ir_of(model)))
    ov_model.reshape(
        {INPUT_NAME: ov.PartialShape([1, ov.Dimension(1, MAX_SIDE), ov.Dimension(1, MAX_SIDE), 3])}
    )
    config = {
        "PERF_COUNT": "YES",
        "INFERENCE_PRECISION_HINT": precision,
        "INFERENCE_NUM_THREADS": str(threads),
        "NUM_STREAMS": "1",
    }
    return ov_model, core.compile_model(ov_model, "CPU", config)


def _kernel(info: Any) -> str:
    """`node_type (exec_type)` of one profiling entry, e.g. `Convolution (brgconv_avx512_amx_I8)`."""
    return f"{info.node_type} ({info.exec_type})" if info.exec_type else str(info.node_type)


def profile_model(
    model: Path, image: np.ndarray, precision: str, threads: int, runs: int, warmup: int
) -> Profile:
    """Profile `model` on `image` ((H, W, 3) uint8 RGB): `runs` timed inferences after `warmup`."""
    ov_model, compiled = _compile(model, precision, threads)
    stages = stage_map(ov_model)
    by_length = sorted(stages, key=len, reverse=True)
    request = compiled.create_infer_request()
    batch = np.ascontiguousarray(image[None])
    for _ in range(warmup):
        request.infer([batch])
    by_stage: dict[str, float] = dict.fromkeys(STAGES, 0.0)
    by_type: dict[str, float] = defaultdict(float)
    walls: list[float] = []
    for _ in range(runs):
        start = time.perf_counter()
        request.infer([batch])
        walls.append(time.perf_counter() - start)
        for info in request.get_profiling_info():
            if str(info.status) != "Status.EXECUTED":
                continue
            ms = info.real_time.total_seconds() * 1e3 / runs
            by_stage[stage_of(info.node_name, stages, by_length)] += ms
            by_type[_kernel(info)] += ms
    return Profile(
        model=str(model),
        precision=precision,
        threads=threads,
        runs=runs,
        image_shape=tuple(image.shape),
        by_stage_ms=by_stage,
        by_type_ms=dict(sorted(by_type.items(), key=lambda item: -item[1])),
        total_ms=sum(by_stage.values()),
        wall_median_ms=statistics.median(walls) * 1e3,
        wall_min_ms=min(walls) * 1e3,
        wall_max_ms=max(walls) * 1e3,
    )


def _table(title: str, rows: Mapping[str, float], total: float, limit: int | None = None) -> list[str]:
    """A text table of `rows` (ms) with their share of `total`, the rest after `limit` rows as one."""
    items = list(rows.items())
    if limit is not None and len(items) > limit:
        items = [*items[:limit], (f"(other {len(items) - limit})", sum(v for _, v in items[limit:]))]
    width = max(len(title), *(len(k) for k, _ in items), 5)
    lines = [f"{title:<{width}}  {'ms':>9}  {'share':>6}"]
    lines += [f"{key:<{width}}  {ms:9.2f}  {ms / total if total else 0.0:6.1%}" for key, ms in items]
    lines.append(f"{'total':<{width}}  {total:9.2f}  {1.0 if total else 0.0:6.1%}")
    return lines


def format_profile(profile: Profile, top: int) -> str:
    """Both tables and the wall time as text."""
    head = (
        f"{profile.model}: image {'x'.join(map(str, profile.image_shape))}, OpenVINO {profile.precision} hint, "
        f"{profile.threads} threads, mean of {profile.runs} runs; wall per inference median "
        f"{profile.wall_median_ms:.1f} ms (min {profile.wall_min_ms:.1f}, max {profile.wall_max_ms:.1f})"
    )
    stage = _table("stage", profile.by_stage_ms, profile.total_ms)
    kind = _table("kernel (exec type)", profile.by_type_ms, profile.total_ms, top)
    return "\n".join([head, "", *stage, "", *kind])


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG, description="OpenVINO per-node profile, by stage and kernel type."
    )
    parser.add_argument(
        "--model", type=Path, required=True, help="an mrm-export ONNX (fp32, or int8 wrapper)"
    )
    parser.add_argument(
        "--image", type=Path, help="RGB image (default: the packaged KITTI verification frame)"
    )
    parser.add_argument("--runs", type=int, default=5, help="profiled runs (default 5)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")
    parser.add_argument("--threads", type=int, default=0, help="inference threads, 0 = the cores (default)")
    parser.add_argument("--precision", default="auto", choices=["auto", "bf16", "f32"], help="precision hint")
    parser.add_argument("--top", type=int, default=15, help="kernel rows shown (default 15)")
    parser.add_argument("--json-out", type=Path, help="also write the profile as JSON")
    return parser


def _run(args: argparse.Namespace) -> int:
    from export.onnx_export import packaged_verify_frame, read_rgb
    from service.engine.session import available_cores, resolve_precision

    if not args.model.is_file():
        raise CliError(f"not found: {args.model}")
    if args.runs < 1 or args.warmup < 0:
        raise CliError("--runs must be >= 1 and --warmup >= 0")
    image = read_rgb(args.image or packaged_verify_frame())
    threads = args.threads or available_cores()
    profile = profile_model(
        args.model, image, resolve_precision(args.precision), threads, args.runs, args.warmup
    )
    sys.stdout.write(format_profile(profile, args.top) + "\n")
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(asdict(profile), indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(False)
    try:
        return _run(args)
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
