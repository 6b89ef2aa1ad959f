"""`python -m benchmarks.load`: load, soak and fault test of a real `mrm-serve` on 127.0.0.1.

N client threads post zero-filled PNGs of mixed sizes for `--duration-s`; every `--disconnect-every`-th
request instead sends its headers and half its body and hangs up. The server's resident memory is sampled
throughout. At the end a last wave of requests is sent and SIGTERM arrives while they are in flight
(`--no-sigterm` skips it). Reports status codes, p50/p99 latency per image size, and RSS over time, as
Markdown tables on stdout.
"""

from __future__ import annotations

import argparse
import io
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from PIL import Image
from tqdm import tqdm

SERVE = Path(sys.executable).with_name("mrm-serve")
DISCONNECT = "client hung up"


@dataclass
class Results:
    """Every request's (size label, status or error name, seconds), and RSS samples (seconds, MiB)."""

    requests: list[tuple[str, str, float]] = field(default_factory=list)
    rss: list[tuple[float, float]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, size: str, outcome: str, seconds: float) -> None:
        with self.lock:
            self.requests.append((size, outcome, seconds))


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.load", description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="ONNX model to serve")
    parser.add_argument("--clients", type=int, default=24, help="concurrent client threads (24)")
    parser.add_argument("--duration-s", type=float, default=60.0, help="length of the load phase (60)")
    parser.add_argument(
        "--sizes", default="640x480,1242x375,1920x1080,4000x3000", help="image sizes WxH, used in turn"
    )
    parser.add_argument("--disconnect-every", type=int, default=10, help="every k-th request hangs up (10)")
    parser.add_argument("--no-sigterm", action="store_true", help="skip the SIGTERM-in-flight phase")
    parser.add_argument("--rss-rows", type=int, default=10, help="rows of the RSS-over-time table (10)")
    parser.add_argument(
        "serve_args", nargs="*", help="extra mrm-serve flags after --, e.g. -- --provider cpu --threads 2"
    )
    return parser.parse_args(argv)


def zero_png(size: str) -> bytes:
    width, height = (int(side) for side in size.split("x"))
    buffer = io.BytesIO()
    Image.fromarray(np.zeros((height, width, 3), np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_server(model: Path, port: int, extra: Sequence[str], log: Path) -> subprocess.Popen[bytes]:
    command = [str(SERVE), "--host", "127.0.0.1", "--port", str(port), "--model", str(model), *extra]
    with log.open("wb") as handle:
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    process.kill()
    raise SystemExit(f"mrm-serve did not get ready; its log:\n{log.read_text()[-2000:]}")


def rss_mib(pid: int, field_name: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field_name + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def sample_rss(pid: int, results: Results, stop: threading.Event, start: float) -> None:
    while not stop.wait(0.25):
        try:
            results.rss.append((time.monotonic() - start, rss_mib(pid)))
        except OSError:
            return


def hang_up(port: int, body: bytes) -> None:
    """Send the headers and half the body of a request, then close the socket."""
    head = f"POST /v1/depth HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\nContent-Length: {len(body)}\r\n\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(head.encode("ascii") + body[: len(body) // 2])


def one_request(client: httpx.Client, size: str, body: bytes, results: Results) -> None:
    start = time.perf_counter()
    try:
        outcome = str(
            client.post("/v1/depth", content=body, headers={"content-type": "image/png"}).status_code
        )
    except httpx.HTTPError as exc:
        outcome = type(exc).__name__
    results.add(size, outcome, time.perf_counter() - start)


def client_loop(
    index: int, port: int, images: dict[str, bytes], args: argparse.Namespace, results: Results, until: float
) -> None:
    sizes = list(images)
    count = index
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as client:
        while time.monotonic() < until:
            size = sizes[count % len(sizes)]
            count += 1
            if args.disconnect_every and count % args.disconnect_every == 0:
                hang_up(port, images[size])
                results.add(size, DISCONNECT, 0.0)
                continue
            one_request(client, size, images[size], results)


def run_load(port: int, images: dict[str, bytes], args: argparse.Namespace, results: Results) -> None:
    until = time.monotonic() + args.duration_s
    threads = [
        threading.Thread(target=client_loop, args=(index, port, images, args, results, until))
        for index in range(args.clients)
    ]
    for thread in threads:
        thread.start()
    total = round(args.duration_s)
    with tqdm(total=total, unit="s", desc="load", file=sys.stderr) as bar:
        while any(thread.is_alive() for thread in threads):
            time.sleep(1)
            bar.update(1 if bar.n < total else 0)
    for thread in threads:
        thread.join()


def sigterm_wave(
    process: subprocess.Popen[bytes], port: int, images: dict[str, bytes], clients: int
) -> Results:
    """`clients` requests in flight, then SIGTERM; their outcomes."""
    wave = Results()
    sizes = list(images)
    http = [httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) for _ in range(clients)]
    threads = [
        threading.Thread(
            target=one_request, args=(client, sizes[i % len(sizes)], images[sizes[i % len(sizes)]], wave)
        )
        for i, client in enumerate(http)
    ]
    for thread in threads:
        thread.start()
    time.sleep(0.3)
    process.send_signal(signal.SIGTERM)
    for thread, client in zip(threads, http, strict=True):
        thread.join()
        client.close()
    return wave


def percentile_ms(values: list[float], q: float) -> str:
    return f"{np.percentile(values, q) * 1000:.0f}" if values else "-"


def status_table(title: str, results: Results) -> str:
    counts = Counter(outcome for _, outcome, _ in results.requests)
    rows = [f"| {outcome} | {count} |" for outcome, count in sorted(counts.items())]
    return "\n".join([f"{title}\n", "| status | requests |", "|---|---|", *rows, ""])


def latency_table(results: Results) -> str:
    rows = []
    for size in sorted({size for size, _, _ in results.requests}):
        ok = [s for sz, outcome, s in results.requests if sz == size and outcome == "200"]
        rows.append(f"| {size} | {len(ok)} | {percentile_ms(ok, 50)} | {percentile_ms(ok, 99)} |")
    header = ["Latency of the 200s\n", "| image | 200s | p50 ms | p99 ms |", "|---|---|---|---|"]
    return "\n".join([*header, *rows, ""])


def rss_table(results: Results, rows: int, peak_mib: float) -> str:
    samples = results.rss
    step = max(1, len(samples) // rows)
    lines = [f"| {t:.0f} | {mib:.0f} |" for t, mib in samples[::step]]
    header = [f"Server RSS over time (peak VmHWM {peak_mib:.0f} MiB)\n", "| t s | RSS MiB |", "|---|---|"]
    return "\n".join([*header, *lines, ""])


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    images = {size: zero_png(size) for size in args.sizes.split(",")}
    port = free_port()
    log = Path(tempfile.mkstemp(prefix="mrm-load-", suffix=".log")[1])
    process = start_server(args.model, port, args.serve_args, log)
    results, stop = Results(), threading.Event()
    sampler = threading.Thread(target=sample_rss, args=(process.pid, results, stop, time.monotonic()))
    sampler.start()
    try:
        run_load(port, images, args, results)
        time.sleep(1.0)
        peak = rss_mib(process.pid, "VmHWM")
        idle = rss_mib(process.pid)
    finally:
        stop.set()
        sampler.join()
    report = [
        status_table(f"Load: {args.clients} clients for {args.duration_s:g} s, sizes {args.sizes}", results),
        latency_table(results),
        rss_table(results, args.rss_rows, peak),
        f"RSS after the load, idle: {idle:.0f} MiB\n",
    ]
    if not args.no_sigterm:
        wave = sigterm_wave(process, port, images, args.clients)
        report.append(status_table(f"SIGTERM with {args.clients} requests in flight", wave))
    else:
        process.send_signal(signal.SIGTERM)
    exit_code = process.wait(timeout=120)
    text = log.read_text(errors="replace")
    report.append(
        f"mrm-serve exit status {exit_code}; log lines {len(text.splitlines())}, "
        f"tracebacks {text.count('Traceback')}; log: {log}\n"
    )
    sys.stdout.write("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
