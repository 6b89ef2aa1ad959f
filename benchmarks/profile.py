"""Where the served graph's time goes: `python -m benchmarks.profile --model M [--runs 5] [--runtime auto]`.

Prints the runtime's per-node timings, averaged over `--runs` inferences after `--warmup`, summed two ways: by
executed kernel type and by network stage (`STAGES`). The rows of each table sum to the total of the node
timings; beside it the median wall time of one inference, the runtime's overhead outside the nodes being the
difference. `--runtime auto` (default) profiles the runtime the service serves on this machine: OpenVINO where
its EP runs, else onnxruntime's CPU EP (`service.engine.openvino.unavailable_reason`).

OpenVINO route: the model runs on the `openvino` runtime directly (`Core.compile_model` with `PERF_COUNT: YES`,
then `InferRequest.get_profiling_info()`), not through onnxruntime: the OpenVINO plugin EP accepts `PERF_COUNT`
in its `load_config` but exposes no per-node counters (onnxruntime's own profiler sees one node, the whole EP).
The configuration is the service's (`service.engine.openvino.provider_options`): one stream, `--threads`
threads, the precision hint (`auto`: bf16 where the CPU runs it natively), batch 1 and H, W dynamic. An int8
model (the `EPContext` wrapper of `export.quantize`) is profiled through the IR it names; an fp32 ONNX is read
as it is. Kernel rows: OpenVINO's node type and implementation, e.g. `Convolution (brgconv_avx512_amx_I8)`.

onnxruntime route: the CPU EP session with the service's options (`service.engine.session.session_options`)
and onnxruntime's profiler on; the node events of the timed runs (the last `--runs` `model_run` spans) are
summed, and stages come from the optimised graph onnxruntime writes beside the trace (its node names are the
trace's). Kernel rows: the operator, with its domain where it is not ONNX's, e.g. `Conv (nchwc)`.

The input is `--image` (default: the packaged KITTI verification frame) at its own size. Stages come from the
node names, which are the exporter's module paths (`/network/initial/conv3/Conv`), and, for the refinement's
unscoped ops (`/network/refinement/Gather_2`), from the graph: the correlation is what is reachable from the
outputs of its two feature convs `c_conv1a` / `c_conv1b` up to `r_conv1_1`; the other unscoped refinement ops
are the two warps. Ops outside `/network/` are pre-processing when the network depends on them, else
post-processing. Nodes that a runtime inserts or renames (reorders, precision converts, fused nodes) are matched
to the original node their name starts with, else to the first exporter-named node downstream, else counted as
`inserted by the runtime`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.cli_common import CliError, OneLineArgumentParser, setup_logging

PROG = "python -m benchmarks.profile"
INSERTED = "inserted by the runtime"
RUNTIMES = ("auto", "openvino", "onnxruntime")
#: Stage rows, in network order.
STAGES = (
    "pre-processing",
    "stem",
    "initial estimator",
    "warps",
    "correlation",
    "refinement",
    "post-processing",
    INSERTED,
)
#: Module-path prefixes of the scoped stages.
_PREFIXES = (
    ("/network/stem/", "stem"),
    ("/network/initial/", "initial estimator"),
)
_REFINEMENT = "/network/refinement/"
_CORRELATION_CONVS = ("c_conv1a", "c_conv1b")
_CORRELATION_END = "r_conv1_1"
#: Suffix of onnxruntime's trace events of one node's kernel.
_KERNEL_TIME = "_kernel_time"


@dataclass(frozen=True)
class Profile:
    """Mean milliseconds per inference: per (stage), per (kernel type), and their total; wall time."""

    model: str
    runtime: str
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


def _onnx_graph(graph: Any) -> tuple[list[str], dict[str, list[str]], dict[str, list[str]]]:
    """(names, consumers, producers) of an `onnx.GraphProto`'s nodes."""
    made_by = {output: node.name for node in graph.node for output in node.output}
    consumers: dict[str, list[str]] = defaultdict(list)
    producers: dict[str, list[str]] = defaultdict(list)
    for node in graph.node:
        for source in (made_by[value] for value in node.input if value in made_by):
            consumers[source].append(node.name)
            producers[node.name].append(source)
    return [node.name for node in graph.node], consumers, producers


def stage_map(model: Any) -> dict[str, str]:
    """Stage (one of STAGES) of every op of an `openvino.Model`, by friendly name (module docstring)."""
    names = [op.get_friendly_name() for op in model.get_ops()]
    return stages_of(names, *_graph(model))


def stages_of(
    names: Sequence[str], consumers: Mapping[str, list[str]], producers: Mapping[str, list[str]]
) -> dict[str, str]:
    """Stage (one of STAGES) of each of a graph's nodes `names`, given its edges (module docstring)."""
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
    return INSERTED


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


def _timed(infer: Any, runs: int, warmup: int) -> list[float]:
    """Seconds of each of `runs` calls of `infer()` after `warmup` untimed ones."""
    for _ in range(warmup):
        infer()
    walls = []
    for _ in range(runs):
        start = time.perf_counter()
        infer()
        walls.append(time.perf_counter() - start)
    return walls


def _openvino_nodes(
    model: Path, batch: np.ndarray, precision: str, threads: int, runs: int, warmup: int
) -> tuple[list[tuple[str, str, float]], list[float]]:
    """((stage, kernel, ms per inference) of every executed node, wall seconds) on OpenVINO."""
    ov_model, compiled = _compile(model, precision, threads)
    stages = stage_map(ov_model)
    by_length = sorted(stages, key=len, reverse=True)
    request = compiled.create_infer_request()
    rows: list[tuple[str, str, float]] = []

    def infer() -> None:
        request.infer([batch])

    walls = _timed(infer, 0, warmup)
    for _ in range(runs):
        walls += _timed(infer, 1, 0)
        rows += [
            (
                stage_of(info.node_name, stages, by_length),
                _kernel(info),
                info.real_time.total_seconds() * 1e3 / runs,
            )
            for info in request.get_profiling_info()
            if str(info.status) == "Status.EXECUTED"
        ]
    return rows, walls


def _timed_events(events: list[dict[str, Any]], runs: int) -> list[dict[str, Any]]:
    """The node events of onnxruntime's trace inside its last `runs` `model_run` spans."""
    spans = sorted(
        (e["ts"], e["ts"] + e["dur"])
        for e in events
        if e.get("cat") == "Session" and e["name"] == "model_run"
    )[-runs:]
    return [
        e
        for e in events
        if e.get("cat") == "Node"
        and e["name"].endswith(_KERNEL_TIME)
        and any(start <= e["ts"] <= end for start, end in spans)
    ]


def _onnxruntime_nodes(
    model: Path, batch: np.ndarray, threads: int, runs: int, warmup: int
) -> tuple[list[tuple[str, str, float]], list[float]]:
    """((stage, kernel, ms per inference) of every executed node, wall seconds) on onnxruntime's CPU EP."""
    import onnx
    import onnxruntime as ort

    from service.contract import CPU_EP, INPUT_NAME
    from service.engine.session import SessionConfig, session_options

    with tempfile.TemporaryDirectory(prefix="mrm-profile-") as folder:
        options = session_options(threads, SessionConfig(threads=threads))
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(folder) / "trace")
        options.optimized_model_filepath = str(Path(folder) / "optimized.onnx")
        try:
            session = ort.InferenceSession(str(model), options, providers=[CPU_EP])
        except Exception as exc:  # onnxruntime's own types; an int8 EPContext model needs OpenVINO
            raise CliError(f"onnxruntime's CPU EP cannot run {model}: {str(exc).splitlines()[0]}") from exc
        walls = _timed(lambda: session.run(None, {INPUT_NAME: batch}), runs, warmup)
        events = json.loads(Path(session.end_profiling()).read_text())
        graph = onnx.load(options.optimized_model_filepath, load_external_data=False).graph
    stages = stages_of(*_onnx_graph(graph))
    by_length = sorted(stages, key=len, reverse=True)
    domains = {node.name: node.domain for node in graph.node}
    rows = []
    for event in _timed_events(events, runs):
        name = event["name"][: -len(_KERNEL_TIME)]
        domain = domains.get(name, "").rpartition(".")[2]
        kernel = f"{event['args']['op_name']} ({domain})" if domain else str(event["args"]["op_name"])
        rows.append((stage_of(name, stages, by_length), kernel, event["dur"] / 1e3 / runs))
    return rows, walls


def resolve_runtime(runtime: str) -> str:
    """`runtime` with `auto` resolved: the one the service serves on here (module docstring)."""
    if runtime != "auto":
        return runtime
    from service.engine.openvino import unavailable_reason

    return "openvino" if unavailable_reason() is None else "onnxruntime"


def profile_model(
    model: Path,
    image: np.ndarray,
    precision: str,
    threads: int,
    runs: int,
    warmup: int,
    runtime: str = "openvino",
) -> Profile:
    """Profile `model` on `image` ((H, W, 3) uint8 RGB) on `runtime` (`openvino` or `onnxruntime`): `runs`
    timed inferences after `warmup`. `precision` is OpenVINO's hint (onnxruntime runs the graph's own)."""
    batch = np.ascontiguousarray(image[None])
    if runtime == "onnxruntime":
        rows, walls = _onnxruntime_nodes(model, batch, threads, runs, warmup)
        precision = "graph"
    else:
        rows, walls = _openvino_nodes(model, batch, precision, threads, runs, warmup)
    by_stage: dict[str, float] = dict.fromkeys(STAGES, 0.0)
    by_type: dict[str, float] = defaultdict(float)
    for stage, kernel, ms in rows:
        by_stage[stage] += ms
        by_type[kernel] += ms
    return Profile(
        model=str(model),
        runtime=runtime,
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


def _route(profile: Profile) -> str:
    if profile.runtime == "onnxruntime":
        return "onnxruntime CPU EP"
    return f"OpenVINO {profile.precision} hint"


def format_profile(profile: Profile, top: int) -> str:
    """Both tables and the wall time as text."""
    head = (
        f"{profile.model}: image {'x'.join(map(str, profile.image_shape))}, {_route(profile)}, "
        f"{profile.threads} threads, mean of {profile.runs} runs; wall per inference median "
        f"{profile.wall_median_ms:.1f} ms (min {profile.wall_min_ms:.1f}, max {profile.wall_max_ms:.1f})"
    )
    stage = _table("stage", profile.by_stage_ms, profile.total_ms)
    kind = _table("kernel (exec type)", profile.by_type_ms, profile.total_ms, top)
    return "\n".join([head, "", *stage, "", *kind])


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG, description="Per-node profile (OpenVINO or onnxruntime), by stage and kernel type."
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
    parser.add_argument(
        "--precision", default="auto", choices=["auto", "bf16", "f32"], help="OpenVINO's precision hint"
    )
    parser.add_argument(
        "--runtime",
        default="auto",
        choices=list(RUNTIMES),
        help="openvino, onnxruntime (its CPU EP); auto (default): the one the service serves on here",
    )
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
    runtime = resolve_runtime(args.runtime)
    precision = resolve_precision(args.precision)
    profile = profile_model(args.model, image, precision, threads, args.runs, args.warmup, runtime)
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
