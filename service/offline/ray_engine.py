"""`mrm-predict --engine ray`: the same per-input work (`service.offline.predict.process`) on a Ray cluster.

Ray Data reads the list of inputs and runs `map_batches` with an actor class: each actor loads one model
session (`service.engine.session.load_session`, the local engine's factory) and writes the outputs itself,
the same files the local engine writes, so the cluster's nodes need the model, the inputs and the output
folder at the same paths (a shared file system). Why actors and not tasks: a session takes seconds to
load and is then reused for every input the actor gets. Paths travel as bytes (`os.fsencode`): a file
name need not be UTF-8, and Arrow strings must be. `ray` is imported here only, so the rest of the
service runs without it (the `ray` extra).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from service.engine.session import SessionConfig, load_session
from service.errors import ModelLoadError, UnsupportedParameterError
from service.maps.pipeline import check_request

if TYPE_CHECKING:
    from service.offline.predict import Item, PredictOptions

#: Seconds to wait for a TCP connection to a named cluster (and for Ray to reach its GCS): `ray.init` on an
#: address where nothing listens retries for minutes before it gives up.
#: Ray's switch (`ray._private.ray_constants.ENABLE_RAY_CLUSTER`) that, set to 0, keeps a single-node instance on
#: 127.0.0.1; it must be in the environment before Ray is imported, and worker processes inherit it.
LOOPBACK_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
CONNECT_TIMEOUT_S = 5.0
#: Attempts `ray.init` makes to reach a named cluster's GCS, each bounded by Ray's own RPC timeouts (Ray's
#: default is 20: minutes where a port answers but is no GCS). Set through Ray's RAY_gcs_server_port_wait_time_s
#: unless that is given.
GCS_ATTEMPTS = 1
#: Addresses Ray resolves itself (a running local instance, or a new one), with nothing to probe.
UNPROBED = frozenset({"auto", "local"})


class RayEngineError(Exception):
    """Ray is missing or the cluster cannot run the job (one-line `detail`)."""

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


def import_ray() -> ModuleType:
    """Ray with Ray Data, or RayEngineError saying which package to install."""
    try:
        import ray
        import ray.data  # Ray Data is a separate extra of ray
    except ImportError as exc:
        raise RayEngineError(
            "--engine ray needs Ray Data: pip install 'ray[data]>=2.9' (or monoresmatch[ray])"
        ) from exc
    return ray


class Predictor:
    """A Ray Data actor: one session, then `process` on each input of every batch it is given.

    A batch is {"source": bytes paths, "output": bytes paths}; the answer is {"source": the same,
    "error": "" where the input was written, else the one-line reason, "focal": where the written map's focal
    came from, "" for a failed input}."""

    def __init__(self, model: str, config: SessionConfig, options: PredictOptions) -> None:
        self.session = load_session(Path(model), config)
        check_request(options.request, self.session)
        self.options = options

    def __call__(self, batch: dict[str, Any]) -> dict[str, list[Any]]:
        from service.offline.predict import INPUT_ERRORS, Item, describe, process

        errors, focals = [], []
        for source, output in zip(batch["source"], batch["output"], strict=True):
            item = Item(Path(os.fsdecode(source)), Path(os.fsdecode(output)))
            try:
                focals.append(process(self.session, self.options, item).focal_source)
                errors.append("")
            except INPUT_ERRORS as exc:
                errors.append(describe(exc))
                focals.append("")
        return {"source": list(batch["source"]), "error": errors, "focal": focals}


def host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a `HOST:PORT`, `[IPv6]:PORT` or `ray://HOST:PORT` address; None for `auto`, `local`
    or anything else without a numeric port (Ray reports those itself)."""
    if address in UNPROBED:
        return None
    bare = address.removeprefix("ray://").rstrip("/")
    host, sep, port = bare.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.removeprefix("[").removesuffix("]"), int(port)


def probe(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise RayEngineError naming `address` unless a TCP connection to its host:port opens within
    `timeout_s`; addresses without one (`auto`, `local`) pass unchecked."""
    target = host_port(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise RayEngineError(f"cannot reach the Ray cluster at {address}: {reason}") from exc


def reach(address: str | None) -> None:
    """Ray importable and the cluster `address` (or RAY_ADDRESS) listening, else RayEngineError: the checks
    worth making before anything slow (loading the model, `ray.init`).

    For a local instance (no cluster named) Ray is first told to keep to the loopback
    (`LOOPBACK_ONLY_ENV`, read when Ray is imported): it would otherwise talk to itself over the node's own
    address."""
    if _starts_local(address):
        os.environ.setdefault(LOOPBACK_ONLY_ENV, "0")
    import_ray()
    target = _named(address)
    if target:
        probe(target)


def _starts_local(address: str | None) -> bool:
    """Whether `ray.init(address)` starts a local instance rather than joining a cluster."""
    return address == "local" or (address is None and "RAY_ADDRESS" not in os.environ)


def _named(address: str | None) -> str | None:
    """The address `ray.init(address)` joins: RAY_ADDRESS where `address` is None or `auto`, as Ray does."""
    if address in (None, "auto") and os.environ.get("RAY_ADDRESS"):
        return os.environ["RAY_ADDRESS"]
    return address


def _init(ray: ModuleType, address: str | None, actors: int) -> None:
    """Join `address` (or RAY_ADDRESS), or start a local instance with a CPU for each actor (after `reach`)."""
    if ray.is_initialized():
        return
    target = _named(address)
    if target and host_port(target) is not None:
        os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(GCS_ATTEMPTS))
    quiet: dict[str, Any] = {
        "logging_level": logging.WARNING,
        "include_dashboard": False,
        "log_to_driver": False,
    }
    if _starts_local(address):
        quiet["num_cpus"] = max(actors, os.cpu_count() or 1)
    try:
        ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise RayEngineError(f"cannot start or join Ray at {address or 'local'}: {exc}") from exc


def _threads(config: SessionConfig, actors: int) -> SessionConfig:
    """`--threads 0` on Ray: the cores split between the actors (a node runs all of them, locally)."""
    if config.threads:
        return config
    return replace(config, threads=max(1, (os.cpu_count() or 1) // actors))


def run_ray(
    items: Sequence[Item],
    options: PredictOptions,
    model: Path,
    config: SessionConfig,
    address: str | None,
    actors: int,
) -> tuple[list[tuple[Path, str]], Counter[str]]:
    """Process `items` on `actors` Ray actors; returns the (input, reason) of each one that failed, in input
    order, and where the focal of each written map came from. Raises RayEngineError (no Ray, no cluster, a
    model the actors cannot load)."""
    reach(address)
    ray = import_ray()
    _init(ray, address, actors)
    logging.getLogger("ray.data").setLevel(logging.ERROR)  # its INFO plan and the "progress bars off" note
    ray.data.DataContext.get_current().enable_progress_bars = False
    rows = [{"source": os.fsencode(item.source), "output": os.fsencode(item.output)} for item in items]
    with warnings.catch_warnings():
        # max_restarts=0 through the only hook 2.9 .. 2.61 share (deprecated in 2.61): a restartable actor gets
        # an error line from Ray's core for every run, and a lost actor is better a failed run, which resumes
        warnings.filterwarnings("ignore", message=".*ray_remote_args_fn.*")
        dataset = ray.data.from_items(rows, override_num_blocks=len(rows)).map_batches(
            Predictor,
            fn_constructor_kwargs={
                "model": str(model),
                "config": _threads(config, actors),
                "options": options,
            },
            batch_size=1,
            compute=ray.data.ActorPoolStrategy(size=actors),
            num_cpus=1,
            ray_remote_args_fn=lambda: {"max_restarts": 0},
            batch_format="numpy",
        )
    reasons: dict[str, str] = {}
    focal_sources: Counter[str] = Counter()
    try:
        for row in tqdm(
            dataset.iter_rows(), desc="mrm-predict", unit="input", total=len(items), file=sys.stderr
        ):
            reasons[os.fsdecode(row["source"])] = str(row["error"])
            if row["focal"]:
                focal_sources[str(row["focal"])] += 1
    except ray.exceptions.RayError as exc:
        raise RayEngineError(_cause(exc)) from exc
    failures = [(item.source, reasons[str(item.source)]) for item in items if reasons.get(str(item.source))]
    return failures, focal_sources


def _cause(exc: BaseException) -> str:
    """The one-line reason behind a Ray error: the model's own error where an actor could not load it."""
    cause: BaseException | None = exc
    while cause is not None:
        if isinstance(cause, (ModelLoadError, UnsupportedParameterError)):
            return cause.detail
        cause = cause.__cause__
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
