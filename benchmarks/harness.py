"""What every benchmark shares: the packaged frames, the one image reader, sessions as the service builds them, a
real `mrm-serve` on 127.0.0.1, timing, percentiles and the machine's description.

Frames come from package data (`export.frames`: the KITTI 2015 frame of `export/verify_data` and the KITTI object
frames of `export/calibration_data`, sources and licences in their READMEs), so an installed tool needs no data
folder. Images are decoded as the service decodes an upload (`export.frames.decode_rgb`). Sessions come from the
service's one factory (`service.engine.session.open_exact`), so a benchmark times the session that is served.
"""

from __future__ import annotations

import io
import math
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from export.errors import ExportError
from export.frames import decode_rgb, packaged_calibration_images, packaged_verify_frame, read_rgb
from model.cli_common import CliError
from service.engine.cpu import ISA_FLAGS, cpu_class, cpu_flags, cpu_model_name
from service.engine.session import DepthSession, SessionConfig, one_line, open_exact
from service.settings import Precision

#: The default frame of every benchmark: KITTI 2015 000046_10, 1242x375 (package data).
DEFAULT_FRAME = packaged_verify_frame()
_REASON_CHARS = 300


def packaged_frames() -> list[Path]:
    """Every frame the package ships: `DEFAULT_FRAME` first, then the three KITTI object calibration frames."""
    return [DEFAULT_FRAME, *packaged_calibration_images()]


def read_frame(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file, decoded as the service decodes it; CliError (one line) if not."""
    try:
        return read_rgb(path)
    except ExportError as exc:
        raise CliError(str(exc)) from None


def decode_frame(data: bytes) -> np.ndarray:
    """`read_frame` for encoded bytes (an upload)."""
    try:
        return decode_rgb(data)
    except ExportError as exc:
        raise CliError(str(exc)) from None


def jpeg_bytes(image: np.ndarray, quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB as a JPEG file's bytes (Pillow)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def media_type(data: bytes) -> str:
    """`image/<format>` of encoded image bytes (Pillow's identification), for the multipart part."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        return f"image/{(img.format or 'octet-stream').lower()}"


# ---------------------------------------------------------------------------------------------- sessions


@dataclass(frozen=True)
class EngineConfig:
    """What a benchmark row times: the execution provider, OpenVINO's precision hint ("f32" elsewhere), the
    intra-op threads and the OpenVINO streams."""

    provider: str
    precision: Precision
    threads: int
    streams: int = 1

    def describe(self) -> str:
        """`provider precision, N threads, M streams`, for a table's header or note."""
        short = self.provider.replace("ExecutionProvider", "")
        return f"{short} {self.precision}, {self.threads} threads, {self.streams} streams"


def open_engine(model: Path, config: EngineConfig) -> DepthSession:
    """`model` as the service opens it (`service.engine.session.open_exact`) on exactly `config.provider`,
    without warm-up; RuntimeError when another provider started in its place."""
    session_config = SessionConfig(
        threads=config.threads,
        precision=config.precision,
        streams=config.streams,
    )
    session = open_exact(model, config.provider, session_config)
    if session.provider != config.provider:
        raise RuntimeError(f"{config.provider} did not start (onnxruntime runs {list(session.providers)})")
    return session


def short_reason(exc: BaseException) -> str:
    """`service.engine.session.one_line`, cut to 300 characters for a table's note."""
    text = one_line(exc)
    return text if len(text) <= _REASON_CHARS else text[: _REASON_CHARS - 3] + "..."


# -------------------------------------------------------------------------------------------- statistics


def percentile(samples: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (q in (0, 100]) of a non-empty sample: an observed value, never interpolated."""
    if not samples:
        raise ValueError("percentile of an empty sample")
    ordered = sorted(samples)
    rank = max(1, math.ceil(q / 100.0 * len(ordered)))
    return float(ordered[rank - 1])


def relative_error(disp_px: np.ndarray, ref_px: np.ndarray) -> tuple[float, float]:
    """(mean |d - ref| / mean |ref|, max |d - ref| in px); shapes must match."""
    if disp_px.shape != ref_px.shape:
        raise ValueError(f"disparity shape {disp_px.shape} != reference shape {ref_px.shape}")
    diff = np.abs(disp_px.astype(np.float64) - ref_px.astype(np.float64))
    scale = float(np.abs(ref_px.astype(np.float64)).mean())
    mean_diff = float(diff.mean())
    rel = mean_diff / scale if scale > 0 else (0.0 if mean_diff == 0 else math.inf)
    return rel, float(diff.max())


@dataclass(frozen=True)
class Timing:
    """Wall-clock seconds of the timed runs, and what else was measured while they ran."""

    samples_s: tuple[float, ...]
    first_s: float  # the first (untimed warm-up) run; includes OpenVINO's compilation for the input shape
    cpu_share: float  # process CPU time / (wall time x threads) over the timed runs; ~1 when uncontended
    load_avg_1m: float  # os.getloadavg()[0] after the runs

    @property
    def median_s(self) -> float:
        return float(np.median(self.samples_s))

    @property
    def p95_s(self) -> float:
        return percentile(self.samples_s, 95.0)


def time_runs(run: Callable[[], Any], warmup: int, runs: int, threads: int) -> tuple[Timing, Any]:
    """`warmup` untimed calls (at least one), then `runs` timed calls; returns the timing and the last output."""
    start = time.perf_counter()
    out = run()
    first_s = time.perf_counter() - start
    for _ in range(warmup - 1):
        out = run()
    samples = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(runs):
        start = time.perf_counter()
        out = run()
        samples.append(time.perf_counter() - start)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    share = cpu / (wall * threads) if wall > 0 else 0.0
    return Timing(tuple(samples), first_s, share, os.getloadavg()[0]), out


def _second_of_two(call: Callable[[], Any]) -> tuple[float, Any]:
    """(wall seconds, result) of the second of two calls of `call` in a row."""
    call()
    start = time.perf_counter()
    result = call()
    return time.perf_counter() - start, result


def time_interleaved(
    served: Callable[[], Any], local: Callable[[], Any], warmup: int, runs: int, threads: int
) -> tuple[Timing, Timing, Any]:
    """`runs` rounds of `served` twice, then `local` twice, the second call of each pair timed (a load spike
    hits both alike); returns both timings (the first warm-up's time only in `served`'s) and the last output of
    `served`. Why pairs: a call timed right after the other side's ran slower (docs/benchmarks.md#method:
    onnxruntime keeps that side's idle threads spinning, and the caches hold its tensors), while a served request
    in a stream of them follows one of its own."""
    start = time.perf_counter()
    out = served()
    first_s = time.perf_counter() - start
    local()
    for _ in range(warmup - 1):
        out = served()
        local()
    served_s: list[float] = []
    local_s: list[float] = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(runs):
        served_wall, out = _second_of_two(served)
        local_wall, _ = _second_of_two(local)
        served_s.append(served_wall)
        local_s.append(local_wall)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    load = os.getloadavg()[0]
    share = cpu / (wall * threads) if wall > 0 else 0.0
    return Timing(tuple(served_s), first_s, share, load), Timing(tuple(local_s), 0.0, share, load), out


# ------------------------------------------------------------------------------------------------ server


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def console_script(name: str) -> str | None:
    """The path of console script `name`: beside this interpreter (a venv's bin) first, then on PATH."""
    beside = Path(sys.executable).with_name(name)
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which(name)


@contextmanager
def serving(model: Path, port: int, env: Mapping[str, str], ready_timeout_s: float) -> Iterator[float]:
    """Run `mrm-serve --model model` on 127.0.0.1:`port`; yields the cold start (process start to `/readyz` 200,
    s); SIGTERM and wait on exit. Its log goes to this process's stderr."""
    import httpx

    exe = console_script("mrm-serve")
    if exe is None:
        raise RuntimeError("mrm-serve is not installed (pip install -e '.[serve]')")
    start = time.perf_counter()
    proc = subprocess.Popen(
        [exe, "--model", str(model), "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env={**os.environ, **env},
        stdout=subprocess.DEVNULL,
    )
    try:
        url = f"http://127.0.0.1:{port}/readyz"
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"mrm-serve exited with status {proc.returncode} before it was ready")
            try:
                if httpx.get(url, timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.perf_counter() - start > ready_timeout_s:
                raise RuntimeError(f"mrm-serve not ready after {ready_timeout_s:.0f} s")
            time.sleep(0.1)
        yield time.perf_counter() - start
    finally:
        stop_server(proc)


def stop_server(process: subprocess.Popen[bytes]) -> None:
    """SIGTERM (the server drains its requests), then SIGKILL if it is still running after 60 s."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


# ----------------------------------------------------------------------------------------------- machine


def machine_info() -> dict[str, Any]:
    """The machine a report was measured on: CPU model, cores, its int8 class and which of
    `service.engine.cpu.ISA_FLAGS` it has, onnxruntime and its providers, Python, and the 1-minute load average
    now."""
    import onnxruntime as ort

    from service.engine.openvino import available_providers
    from service.engine.session import available_cores

    flags = cpu_flags()
    return {
        "cpu": cpu_model_name(),
        "cores": available_cores(),
        "class": cpu_class(flags),
        "isa": [flag for flag in ISA_FLAGS if flag in flags],
        "onnxruntime": ort.__version__,
        "providers": available_providers(),
        "python": platform.python_version(),
        "load_avg_1m_at_end": os.getloadavg()[0],
    }


def describe_machine(machine: Mapping[str, Any]) -> str:
    """One header line of `machine_info`."""
    isa = ", ".join(machine.get("isa") or ()) or "none of " + "/".join(ISA_FLAGS)
    return (
        f"machine: {machine['cpu']}, {machine['cores']} cores, class {machine.get('class', '?')}, ISA {isa}; "
        f"onnxruntime {machine['onnxruntime']} "
        f"({', '.join(machine['providers'])})"
    )
