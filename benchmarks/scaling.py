"""`python -m benchmarks.scaling`: frames/s and latency of 1, 2, ... `mrm-serve` replicas behind a round-robin
balancer on loopback, at several numbers of concurrent clients.

What it stands in for: `docker-compose.yml` (N replicas behind nginx) or a Kubernetes Service over N pods, on
one machine. Each replica is a real `mrm-serve` process on 127.0.0.1 with its share of the cores: `MRM_THREADS`
= cores / replicas, and its CPU affinity pinned to that many cores of its own (what a CPU limit gives a pod).
The balancer is a small asyncio TCP proxy that hands each new connection to the next replica in turn; clients
open one connection per request (`Connection: close`), so that is per-request round robin, as nginx's.

Each client is a thread POSTing one image (`--image`, default the packaged KITTI frame, as a JPEG) to
`/v1/depth?format=npy` in a loop for `--duration-s`, after an untimed warm-up that reaches every replica.
Frames/s counts answered frames over the window; p50/p99 are nearest-rank client latencies, queueing included
(each replica's queue is `--queue-size`, large enough by default that no request is refused; refusals are
counted as errors). Peak memory is the largest VmHWM (peak resident set) of the replicas at the end.

The clients and the balancer run in this process, on the same cores as the replicas: on a small machine they
take a share of the CPU the replicas would otherwise get.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from benchmarks.harness import (
    DEFAULT_FRAME,
    console_script,
    free_port,
    jpeg_bytes,
    percentile,
    read_frame,
    stop_server,
)
from model.cli_common import CliError, OneLineArgumentParser

PROG = "python -m benchmarks.scaling"
_CHUNK = 1 << 16


@dataclass(frozen=True)
class Point:
    """One measurement: `replicas` x `threads` cores, `clients` concurrent clients."""

    replicas: int
    threads: int
    clients: int
    frames: int
    errors: int
    wall_s: float
    p50_s: float
    p99_s: float
    peak_rss_mib: float

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s

    @property
    def frames_per_s_per_core(self) -> float:
        return self.frames_per_s / (self.replicas * self.threads)


class RoundRobinProxy:
    """A TCP proxy on 127.0.0.1 (port `.port`) giving each new connection to the next backend port in turn."""

    def __init__(self, backends: Sequence[int]) -> None:
        self._backends = itertools.cycle(backends)
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="round-robin", daemon=True)
        self.port = 0

    def __enter__(self) -> RoundRobinProxy:
        self._thread.start()
        if not self._started.wait(10):
            raise CliError("the round-robin proxy did not start")
        return self

    def __exit__(self, *_: object) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)

    def _serve(self) -> None:
        server = self._loop.run_until_complete(asyncio.start_server(self._handle, "127.0.0.1", 0))
        self.port = int(server.sockets[0].getsockname()[1])
        self._started.set()
        self._loop.run_forever()
        server.close()

    async def _handle(self, client_in: asyncio.StreamReader, client_out: asyncio.StreamWriter) -> None:
        backend_in, backend_out = await asyncio.open_connection("127.0.0.1", next(self._backends))
        await asyncio.gather(_pipe(client_in, backend_out), _pipe(backend_in, client_out))


async def _pipe(source: asyncio.StreamReader, sink: asyncio.StreamWriter) -> None:
    try:
        while data := await source.read(_CHUNK):
            sink.write(data)
            await sink.drain()
    except ConnectionError:
        pass
    finally:
        sink.close()


@dataclass
class Replica:
    process: subprocess.Popen[bytes]
    port: int


def _pinned(cores: frozenset[int]) -> Any:
    return lambda: os.sched_setaffinity(0, cores)


@contextmanager
def replicas(
    model: Path, count: int, threads: int, env: dict[str, str], ready_s: float
) -> Iterator[list[Replica]]:
    """Start `count` `mrm-serve` processes, each on `threads` cores of its own; wait until all are ready."""
    exe = console_script("mrm-serve")
    if exe is None:
        raise CliError("mrm-serve is not installed (pip install -e '.[serve]')")
    cores = sorted(os.sched_getaffinity(0))
    started: list[Replica] = []
    try:
        for index in range(count):
            port = free_port()
            own = frozenset(cores[index * threads : (index + 1) * threads])
            process = subprocess.Popen(
                [
                    exe,
                    "--model",
                    str(model),
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(port),
                    "--log-level",
                    "warning",
                ],
                env={**os.environ, **env, "MRM_THREADS": str(threads)},
                stdout=subprocess.DEVNULL,
                preexec_fn=_pinned(own),
            )
            started.append(Replica(process, port))
        for replica in started:
            _wait_ready(replica, ready_s)
        yield started
    finally:
        for replica in started:
            stop_server(replica.process)


def _wait_ready(replica: Replica, ready_s: float) -> None:
    deadline = time.monotonic() + ready_s
    while time.monotonic() < deadline:
        if replica.process.poll() is not None:
            raise CliError(
                f"mrm-serve on port {replica.port} exited with status {replica.process.returncode}"
            )
        try:
            if httpx.get(f"http://127.0.0.1:{replica.port}/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise CliError(f"mrm-serve on port {replica.port} not ready after {ready_s:.0f} s")


def peak_rss_mib(pid: int) -> float:
    """The process's peak resident set (VmHWM), MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise CliError(f"no VmHWM for process {pid}")


@dataclass
class _Tally:
    latencies: list[float]
    errors: int = 0


def _client(url: str, body: bytes, deadline: float, tally: _Tally, lock: threading.Lock) -> None:
    headers = {"content-type": "image/jpeg", "connection": "close"}
    with httpx.Client(timeout=120, limits=httpx.Limits(max_keepalive_connections=0)) as http:
        while time.perf_counter() < deadline:
            start = time.perf_counter()
            try:
                ok = http.post(url, content=body, headers=headers).status_code == 200
            except httpx.HTTPError:
                ok = False
            with lock:
                if ok:
                    tally.latencies.append(time.perf_counter() - start)
                else:
                    tally.errors += 1


def drive(url: str, body: bytes, clients: int, duration_s: float) -> tuple[_Tally, float]:
    """`clients` threads POSTing `body` to `url` until `duration_s` have passed; the tally and the wall time."""
    tally, lock = _Tally([]), threading.Lock()
    start = time.perf_counter()
    workers = [
        threading.Thread(target=_client, args=(url, body, start + duration_s, tally, lock))
        for _ in range(clients)
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    return tally, time.perf_counter() - start


@dataclass(frozen=True)
class Plan:
    model: Path
    image: Path
    replica_counts: tuple[int, ...]
    client_counts: tuple[int, ...]
    cores: int
    duration_s: float
    env: dict[str, str]
    ready_s: float


def _warm_up(url: str, body: bytes, count: int) -> None:
    """Two sequential requests per replica, untimed: round robin sends each replica its first inferences."""
    headers = {"content-type": "image/jpeg", "connection": "close"}
    for _ in range(2 * count):
        response = httpx.post(url, content=body, headers=headers, timeout=120)
        if response.status_code != 200:
            raise CliError(f"warm-up request answered {response.status_code}: {response.text[:200]}")


def _measure(plan: Plan, started: list[Replica], threads: int, bar: tqdm[Any]) -> list[Point]:
    body = jpeg_bytes(read_frame(plan.image))
    points = []
    with RoundRobinProxy([r.port for r in started]) as proxy:
        url = f"http://127.0.0.1:{proxy.port}/v1/depth?format=npy"
        _warm_up(url, body, len(started))
        for clients in plan.client_counts:
            tally, wall_s = drive(url, body, clients, plan.duration_s)
            if not tally.latencies:
                raise CliError(f"no request succeeded with {len(started)} replicas, {clients} clients")
            rss = max(peak_rss_mib(r.process.pid) for r in started)
            p50, p99 = percentile(tally.latencies, 50), percentile(tally.latencies, 99)
            frames = len(tally.latencies)
            points.append(Point(len(started), threads, clients, frames, tally.errors, wall_s, p50, p99, rss))
            bar.update()
    return points


def run(plan: Plan) -> list[Point]:
    """Every (replicas, clients) point of the plan; replicas start once per replica count."""
    points: list[Point] = []
    with tqdm(
        total=len(plan.replica_counts) * len(plan.client_counts), desc="scaling", file=sys.stderr
    ) as bar:
        for count in plan.replica_counts:
            threads = plan.cores // count
            with replicas(plan.model, count, threads, plan.env, plan.ready_s) as started:
                points += _measure(plan, started, threads, bar)
    return points


def format_table(points: Sequence[Point], provider: str = "auto") -> str:
    """Markdown: one row per point, throughput also per core and relative to 1 replica at the same clients. The
    first column names what each replica ran: its MRM_PROVIDER setting (`provider`), one stream, the service's
    precision, and the threads of the row."""
    single = {p.clients: p.frames_per_s for p in points if p.replicas == 1}
    rows = [
        f"| replicas x threads (MRM_PROVIDER={provider}, 1 stream, service precision) | clients | frames/s | frames/s per core | vs 1 replica | p50 s | p99 s | errors | peak RSS / replica (MiB) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for p in points:
        ratio = f"{p.frames_per_s / single[p.clients]:.2f}x" if p.clients in single else "-"
        rows.append(
            f"| {p.replicas} x {p.threads} | {p.clients} | {p.frames_per_s:.2f} | {p.frames_per_s_per_core:.2f} | "
            f"{ratio} | {p.p50_s:.3f} | {p.p99_s:.3f} | {p.errors} | {p.peak_rss_mib:.0f} |"
        )
    return "\n".join(rows) + "\n"


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of integers: {text!r}") from exc
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"values must be >= 1: {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog=PROG, description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "--model", type=Path, required=True, help="exported ONNX model (a small one runs fast)"
    )
    parser.add_argument(
        "--image", type=Path, default=DEFAULT_FRAME, help="image to POST (default: the packaged KITTI frame)"
    )
    parser.add_argument("--replicas", type=_int_list, default=(1, 2), help="replica counts (1,2)")
    parser.add_argument("--clients", type=_int_list, default=(1, 4, 16), help="concurrent clients (1,4,16)")
    parser.add_argument(
        "--cores", type=int, default=len(os.sched_getaffinity(0)), help="cores shared out (all)"
    )
    parser.add_argument("--duration-s", type=float, default=12.0, help="timed window per point, s (12)")
    parser.add_argument(
        "--provider", choices=("auto", "cpu", "openvino"), default="auto", help="MRM_PROVIDER"
    )
    parser.add_argument("--queue-size", type=int, default=32, help="MRM_QUEUE_SIZE of each replica (32)")
    parser.add_argument("--ready-timeout-s", type=float, default=300.0, help="wait for /readyz, s (300)")
    parser.add_argument("--json", type=Path, help="also write the points as JSON here")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if not args.model.is_file() or not args.image.is_file():
            raise CliError(f"not a file: {args.model if not args.model.is_file() else args.image}")
        if args.cores < max(args.replicas) or args.cores > len(os.sched_getaffinity(0)):
            raise CliError(
                f"--cores {args.cores} must be >= the largest replica count and <= the cores available"
            )
        env = {"MRM_PROVIDER": args.provider, "MRM_QUEUE_SIZE": str(args.queue_size)}
        plan = Plan(
            args.model,
            args.image,
            args.replicas,
            args.clients,
            args.cores,
            args.duration_s,
            env,
            args.ready_timeout_s,
        )
        points = run(plan)
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code
    sys.stdout.write(format_table(points, args.provider))
    if args.json is not None:
        payload = [{**asdict(p), "frames_per_s": p.frames_per_s} for p in points]
        args.json.write_text(json.dumps({"command": " ".join(sys.argv), "points": payload}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
