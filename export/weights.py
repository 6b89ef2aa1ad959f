"""Fetch one of the authors' released models and turn it into a verified ONNX plus a checkpoint of ours.

`fetch_model(model, output_dir, source=...)`:

1. obtain the archive: the model's Google Drive file by id (a Drive folder when the id is one), a mirror URL,
   or a local archive or folder. Downloads go through gdown (Drive's confirmation pages, resume with an HTTP
   Range request, a `.part` file renamed on completion) into the cache, `$XDG_CACHE_HOME/monoresmatch/downloads`
   (default `~/.cache/monoresmatch`), with the sha256 beside each entry: a second fetch re-hashes the cached
   file, finds it intact and sends no request;
2. unpack a zip or a tar (any compression) into a temporary folder of the cache;
3. find the TF1 checkpoint inside: `checkpoint` + `model-N.index` + `model-N.data-*`;
4. import it exactly (`model.tf_import.importer.write_imported_checkpoint`) to `NAME.pt` and export the verified
   ONNX `NAME.onnx` (`export.onnx_export.export_model`) with `mrm.trained=true`, `mrm.source` (name and URL or
   file name), `mrm.source_sha256` and the training camera of the registry.

Nothing appears in `output_dir` unless every step passed (atomic renames); a failure is one `WeightsError` line.
Why through our own checkpoint: the ONNX is verified against the PyTorch network, and the PyTorch network
against TensorFlow by the importer's tests, so the served model is the authors' network, not an approximation.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import sys
import tarfile
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from tqdm import tqdm

from export.weights_registry import ReleasedModel
from model.atomic import atomic_path, write_bytes_atomic
from model.sizes import DEFAULT_NET_SIZE
from service import contract

if TYPE_CHECKING:
    from export.onnx_export import ExportReport

log = logging.getLogger(__name__)

#: The archive an mrm-weights model was made from (a metadata key of its own, beside `service.contract`'s).
META_SOURCE_SHA256 = "mrm.source_sha256"

#: What gdown fetches for a Drive file id (the README's `open?id=` link names the same file).
DRIVE_DOWNLOAD_URL = "https://drive.google.com/uc?id={id}"
CACHE_SUBDIR = "monoresmatch"
_TIMEOUT_S = (20.0, 120.0)  # connect, between bytes
_RETRIES = 3
_NETWORK_REASONS = (
    r"Failed to resolve '[^']+'",
    r"Connection refused",
    r"Network is unreachable",
    r"timed out",
    r"Connection reset by peer",
)


class WeightsError(RuntimeError):
    """Fetching, unpacking or finding the weights failed (one-line reason)."""


@dataclass(frozen=True)
class Artefact:
    """The downloaded or local archive (a file) or unpacked Drive folder (a directory)."""

    path: Path
    sha256: str
    origin: str  # URL or file name, for `mrm.source`
    cached: bool  # an entry of the download cache (removed again when it is not a usable archive)


#: A released model is ~170 MB of weights, ~510 MB with its Adam moments: 1 GiB leaves room for both.
MAX_DOWNLOAD_BYTES = 1 << 30
#: The unpacked archive: the checkpoint (as large as the archive: float weights barely compress) and slack.
MAX_UNPACKED_BYTES = 2 << 30
#: A checkpoint folder holds a handful of files; macOS debris doubles them.
MAX_FILES = 1000


@dataclass(frozen=True)
class Limits:
    """Bounds on what a fetch may bring in: the archive's bytes (downloaded or local), and its unpacked bytes
    and file count (checked from the archive's listing before anything is written, and again while writing)."""

    download_bytes: int = MAX_DOWNLOAD_BYTES
    unpacked_bytes: int = MAX_UNPACKED_BYTES
    files: int = MAX_FILES


@dataclass(frozen=True)
class FetchResult:
    onnx: Path
    checkpoint: Path
    source_sha256: str
    origin: str
    report: ExportReport | None = None  # None: the files were already up to date, nothing exported


def cache_root() -> Path:
    """`$XDG_CACHE_HOME/monoresmatch`, default `~/.cache/monoresmatch`."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / CACHE_SUBDIR


def sha256_of(path: Path) -> str:
    """sha256 of a file; of a folder, the sha256 of its sorted `relative/path<TAB>file sha256` lines."""
    if path.is_dir():
        lines = [
            f"{item.relative_to(path).as_posix()}\t{sha256_of(item)}\n"
            for item in sorted(path.rglob("*"))
            if item.is_file()
        ]
        return hashlib.sha256("".join(lines).encode()).hexdigest()
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def public_url(url: str) -> str:
    """`url` without credentials, query or fragment (what the metadata and messages show)."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    port = f":{parts.port}" if parts.port else ""
    return f"{parts.scheme}://{host}{port}{parts.path}"


# ----------------------------------------------------------------------------------------------- download


def _network_reason(exc: BaseException) -> str | None:
    """A short reason when `exc` (or its cause) is a failed connection, else None."""
    import requests

    chain: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and len(chain) < 8:
        chain.append(current)
        current = current.__cause__ or current.__context__
    if not any(isinstance(e, requests.ConnectionError | requests.Timeout) for e in chain):
        return None
    text = " ".join(str(e) for e in chain)
    for pattern in _NETWORK_REASONS:
        if match := re.search(pattern, text):
            return match[0]
    return "no connection"


class _NotAFile(WeightsError):
    """Google Drive gave no file for the id (it may be a folder, or refuse: quota, permissions)."""


def _short(exc: BaseException, limit: int = 240) -> str:
    """`exc` as one line of at most `limit` characters (gdown's messages span several)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _gdown_error(exc: Exception, url: str) -> WeightsError:
    import requests
    from gdown.exceptions import FileURLRetrievalError

    if isinstance(exc, FileURLRetrievalError):
        return _NotAFile(_short(exc))
    if isinstance(exc, requests.HTTPError) and exc.response is not None:
        return WeightsError(f"HTTP {exc.response.status_code} {exc.response.reason} for {public_url(url)}")
    reason = _network_reason(exc)
    if reason is not None:
        return WeightsError(f"cannot reach {urlsplit(url).hostname} ({reason})")
    return WeightsError(
        f"download of {public_url(url)} failed: {_short(exc)}; run the same command again to resume"
    )


class _TooLarge(WeightsError):
    """A download announced or sent more than its limit (its `.part` is removed: nothing to resume)."""


def download_file(url: str, dest: Path, *, drive: bool = False, max_bytes: int = MAX_DOWNLOAD_BYTES) -> None:
    """Download `url` to `dest` with gdown: a resumable `.part` beside `dest`, renamed on completion.

    `drive` keeps gdown's Google Drive cookies (confirmation pages); a mirror is a plain GET, resumed with a
    Range request when a `.part` of an earlier try is there. Raises `WeightsError` (HTTP status, no network,
    an incomplete transfer: the `.part` stays for the next try; `_NotAFile`: Drive gave no file; `_TooLarge`:
    a Content-Length or a transfer over `max_bytes`, stopped at the first chunk past it).
    """
    import gdown
    import requests
    from gdown.exceptions import DownloadError

    dest.parent.mkdir(parents=True, exist_ok=True)
    with tqdm(desc=f"download {dest.name}", unit="B", unit_scale=True, file=sys.stderr, disable=None) as bar:

        def progress(done: int, total: int | None) -> None:
            if max(done, total or 0) > max_bytes:  # raised out of gdown: it stops the transfer
                announced = (
                    f"announces {total} bytes" if total and total > max_bytes else f"sent {done} bytes"
                )
                raise _TooLarge(
                    f"{public_url(url)} {announced}, over the limit of {max_bytes} "
                    "(--max-download-bytes; a released model is under 1 GiB)"
                )
            bar.total = total
            bar.update(done - bar.n)

        try:
            gdown.download(
                url=url,
                output=str(dest),
                quiet=True,
                resume=True,
                progress=progress,
                use_cookies=drive,
                timeout=_TIMEOUT_S,
                retries=_RETRIES,
            )
        except (requests.RequestException, DownloadError, OSError) as exc:
            raise _gdown_error(exc, url) from exc
        except _TooLarge:
            for part in dest.parent.glob(f"{dest.name}*.part"):
                part.unlink(missing_ok=True)
            raise


def download_drive_folder(folder_id: str, dest: Path, max_bytes: int = MAX_DOWNLOAD_BYTES) -> None:
    """A Drive folder into `dest` (downloaded into `dest.part/`, renamed on completion); `_TooLarge` (and the
    folder removed) when its files add up to more than `max_bytes`."""
    import gdown
    import requests
    from gdown.exceptions import DownloadError

    part = dest.with_name(dest.name + ".part")
    part.mkdir(parents=True, exist_ok=True)
    try:
        gdown.download_folder(
            id=folder_id, output=str(part), quiet=False, resume=True, timeout=_TIMEOUT_S, retries=_RETRIES
        )
    except (requests.RequestException, DownloadError, OSError) as exc:
        raise _gdown_error(exc, DRIVE_DOWNLOAD_URL.format(id=folder_id)) from exc
    total = sum(item.stat().st_size for item in part.rglob("*") if item.is_file())
    if total > max_bytes:
        shutil.rmtree(part)
        raise _TooLarge(f"Drive folder {folder_id} holds {total} bytes, over the limit of {max_bytes}")
    os.replace(part, dest)


def _download_from_drive(model: ReleasedModel, dest: Path, max_bytes: int) -> None:
    """The model's Drive id as a file, else as a folder. Raises `WeightsError` naming the browser route."""
    hint = (
        f"download {model.drive_url} in a browser and run `mrm-weights fetch {model.name} --source FILE` "
        "(or --source URL of a mirror)"
    )
    try:
        try:
            download_file(DRIVE_DOWNLOAD_URL.format(id=model.drive_id), dest, drive=True, max_bytes=max_bytes)
        except _NotAFile as file_error:
            log.info("Drive id %s is not a file (%s); trying it as a folder", model.drive_id, file_error)
            try:
                download_drive_folder(model.drive_id, dest, max_bytes)
            except WeightsError as folder_error:
                raise WeightsError(
                    f"Google Drive gives neither a file nor a folder for {model.drive_url} "
                    f"(as a file: {file_error}; as a folder: {folder_error})"
                ) from folder_error
    except WeightsError as exc:
        raise WeightsError(f"cannot download {model.name}: {exc}; {hint}") from exc


def _cached(entry: Path) -> str | None:
    """The sha256 of a complete cache entry, or None (absent, or its content changed: then it is removed)."""
    if not entry.exists():
        return None
    digest_file = entry.with_name(entry.name + ".sha256")
    digest = sha256_of(entry)
    recorded = digest_file.read_text().strip() if digest_file.is_file() else None
    if recorded not in (None, digest):
        log.warning(
            "cached %s changed since it was downloaded (sha256 %s): downloading it again", entry, digest
        )
        _remove_entry(entry)
        return None
    if recorded is None:
        write_bytes_atomic(digest_file, f"{digest}\n".encode())
    return digest


def _remove_entry(entry: Path) -> None:
    if entry.is_dir():
        shutil.rmtree(entry)
    else:
        entry.unlink(missing_ok=True)
    entry.with_name(entry.name + ".sha256").unlink(missing_ok=True)


def download_cached(
    model: ReleasedModel, url: str | None, cache: Path, max_bytes: int = MAX_DOWNLOAD_BYTES
) -> Artefact:
    """The model's Drive file (`url=None`) or `url`, from the cache or downloaded into it (`max_bytes` at most)."""
    key = url or DRIVE_DOWNLOAD_URL.format(id=model.drive_id)
    entry = cache / "downloads" / f"{model.name}-{hashlib.sha256(key.encode()).hexdigest()[:16]}"
    origin = public_url(url) if url else model.drive_url
    digest = _cached(entry)
    if digest is not None:
        log.info("%s: cached %s (sha256 %s), no download", model.name, entry, digest)
        return Artefact(entry, digest, origin, cached=True)
    if url is None:
        _download_from_drive(model, entry, max_bytes)
    else:
        try:
            download_file(url, entry, max_bytes=max_bytes)
        except WeightsError as exc:
            raise WeightsError(f"cannot download {model.name}: {exc}") from exc
    digest = sha256_of(entry)
    write_bytes_atomic(entry.with_name(entry.name + ".sha256"), f"{digest}\n".encode())
    return Artefact(entry, digest, origin, cached=True)


def obtain(model: ReleasedModel, source: str | None, cache: Path, limits: Limits = Limits()) -> Artefact:
    """`source`: None (the model's Drive id), an http(s) URL, or a local archive file or folder.

    A local source must be a regular file (at most `limits.download_bytes`) or a folder: a device
    (`/dev/zero`), a FIFO or a socket would never end."""
    if source is None or source.startswith(("http://", "https://")):
        return download_cached(model, source, cache, limits.download_bytes)
    if "://" in source:
        raise WeightsError(f"--source {source!r}: only http(s) URLs and local files are supported")
    path = Path(source).expanduser()
    if not path.exists():
        raise WeightsError(f"--source {source}: no such file or folder")
    if not (path.is_file() or path.is_dir()):
        raise WeightsError(f"--source {source}: not a regular file or a folder (a device, FIFO or socket)")
    if path.is_file() and path.stat().st_size > limits.download_bytes:
        raise WeightsError(
            f"--source {source}: {path.stat().st_size} bytes, over the limit of {limits.download_bytes} "
            "(--max-download-bytes)"
        )
    return Artefact(path, sha256_of(path), f"file {path.name}", cached=False)


# ---------------------------------------------------------------------------------- unpack and locate


class _Refused(WeightsError):
    """The archive is readable but breaks a bound or a safety rule (not damaged: said as it is)."""


#: tarfile's filter errors, in words.
_TAR_REFUSALS = {
    "AbsolutePathError": "an absolute path",
    "OutsideDestinationError": "a path outside the folder",
    "SpecialFileError": "a device, FIFO or other special file",
    "AbsoluteLinkError": "a link to an absolute path",
    "LinkOutsideDestinationError": "a link out of the folder",
}


class _Budget:
    """Counts files and bytes against `Limits` while an archive is unpacked."""

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.files = 0
        self.bytes = 0

    def check_listing(self, count: int, total: int) -> None:
        """The archive's own listing, before anything is written."""
        self._check(count, total, "lists")

    def add(self, size: int) -> None:
        """One more file of `size` bytes written."""
        self.files += 1
        self.bytes += size
        self._check(self.files, self.bytes, "unpacks to")

    def _check(self, count: int, total: int, verb: str) -> None:
        if count > self.limits.files:
            raise _Refused(f"{verb} {count} files, over the limit of {self.limits.files}")
        if total > self.limits.unpacked_bytes:
            raise _Refused(
                f"{verb} {total} bytes, over the limit of {self.limits.unpacked_bytes} (--max-unpacked-bytes)"
            )


def _unzip(path: Path, work: Path, budget: _Budget) -> None:
    with zipfile.ZipFile(path) as archive:
        members = archive.infolist()
        encrypted = next((m.filename for m in members if m.flag_bits & 0x1), None)
        if encrypted is not None:
            raise _Refused(
                f"is an encrypted zip ({encrypted!r} needs a password): unpack it and pass the folder"
            )
        budget.check_listing(len(members), sum(m.file_size for m in members))
        for member in tqdm(members, desc="unpack", unit="file", file=sys.stderr, disable=None):
            # zipfile drops absolute paths and '..' parts, and stops a member at its listed size
            written = Path(archive.extract(member, work))
            budget.add(written.stat().st_size if written.is_file() else 0)


def _untar(path: Path, work: Path, budget: _Budget) -> None:
    with tarfile.open(path) as archive:
        members = archive.getmembers()
        budget.check_listing(len(members), sum(m.size for m in members if m.isfile()))
        for member in members:  # the safety filter over the whole listing first: all or nothing
            tarfile.data_filter(member, str(work))

        def checked(member: tarfile.TarInfo, dest: str) -> tarfile.TarInfo | None:
            kept = tarfile.data_filter(member, dest)  # no links out of `work`, no devices
            budget.add(member.size if member.isfile() else 0)
            return kept

        archive.extractall(work, members=members, filter=checked)


def _unpack_problem(path: Path, work: Path, limits: Limits) -> str | None:
    """None once the archive at `path` is unpacked into `work`, else what is wrong with it (a phrase)."""
    budget = _Budget(limits)
    try:
        if zipfile.is_zipfile(path):
            _unzip(path, work, budget)
            return None
        if tarfile.is_tarfile(str(path)):
            _untar(path, work, budget)
            return None
        return "is not a zip or tar archive"
    except tarfile.FilterError as exc:
        member = exc.tarinfo.name if exc.tarinfo is not None else "?"
        kind = _TAR_REFUSALS.get(type(exc).__name__, type(exc).__name__)
        raise _Refused(f"holds {member!r}, {kind}: refused") from exc
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, zlib.error, NotImplementedError) as exc:
        return f"is a damaged archive ({_short(exc)})"


def unpack(artefact: Artefact, work: Path, limits: Limits = Limits()) -> Path:
    """The folder holding the archive's files: `artefact.path` itself for a folder, else its zip or tar
    extracted into `work` within `limits`. Raises `WeightsError`, one line naming the archive, for anything
    else: not an archive, a damaged one (a damaged cache entry is removed, so that the next fetch downloads it
    again), an encrypted zip, a tar member the safety filter refuses, too many files or bytes, a full disk."""
    path = artefact.path
    if path.is_dir():
        return path
    try:
        problem = _unpack_problem(path, work, limits)
    except _Refused as exc:
        raise WeightsError(f"{artefact.origin} {exc}") from exc
    except (OSError, RuntimeError) as exc:  # a full disk, a quota; zipfile's RuntimeError for odd members
        raise WeightsError(f"{artefact.origin}: unpacking failed: {_short(exc)}") from exc
    if problem is None:
        return work
    size = path.stat().st_size
    message = f"{artefact.origin} {problem} ({size} bytes, sha256 {artefact.sha256[:12]}...; truncated?)"
    if artefact.cached:
        _remove_entry(path)
        message += "; removed from the cache, the next fetch downloads it again"
    raise WeightsError(message)


def _visible(path: Path, root: Path) -> bool:
    """Not macOS archive debris (`__MACOSX/`, `._name`)."""
    parts = path.relative_to(root).parts
    return "__MACOSX" not in parts and not any(part.startswith("._") for part in parts)


def locate_checkpoint(folder: Path, label: str) -> Path:
    """The TF1 checkpoint prefix (`.../model-N`) in `folder` or below.

    A folder with a `checkpoint` file resolves to the prefix that file names (`importer.resolve_prefix`);
    without one, a single `model-N.index` is taken. Raises `WeightsError` for none, several, or a prefix
    without its `.data-*` shard.
    """
    from model.checkpoint import CheckpointError
    from model.tf_import.importer import resolve_prefix

    indexes = [p for p in sorted(folder.rglob("*.index")) if _visible(p, folder)]
    with_state = sorted({p.parent for p in indexes if (p.parent / "checkpoint").is_file()})
    try:
        prefixes = [resolve_prefix(d) for d in with_state] or [p.with_suffix("") for p in indexes]
    except CheckpointError as exc:
        raise WeightsError(f"{label}: {exc}") from exc
    if not prefixes:
        raise WeightsError(
            f"{label} holds no TensorFlow checkpoint (checkpoint + model-N.index + model-N.data-*)"
        )
    if len(prefixes) > 1:
        found = ", ".join(p.relative_to(folder).as_posix() for p in prefixes)
        raise WeightsError(f"{label} holds several TensorFlow checkpoints ({found}); unpack it and pick one")
    prefix = prefixes[0]
    if not list(prefix.parent.glob(f"{prefix.name}.data-*")):
        raise WeightsError(f"{label}: {prefix.name}.index has no {prefix.name}.data-* shard beside it")
    return prefix


# ------------------------------------------------------------------------------------------- import, export


def is_up_to_date(
    onnx_path: Path, checkpoint: Path, sha256: str, net_size: tuple[int, int], flip: bool, int8: bool = False
) -> bool:
    """True when both files exist (and, for an NNCF int8 model, the IR beside the ONNX) and the ONNX came from
    the archive `sha256` at this net size, flip and precision."""
    from export.quantize import QUANTIZATION_TAG, ir_paths

    if not (onnx_path.is_file() and checkpoint.is_file()):
        return False
    import onnx

    try:
        props = {p.key: p.value for p in onnx.load(str(onnx_path), load_external_data=False).metadata_props}
    except Exception:  # any unreadable file is simply not up to date
        return False
    wanted = {
        META_SOURCE_SHA256: sha256,
        contract.META_NET_HEIGHT: str(net_size[0]),
        contract.META_NET_WIDTH: str(net_size[1]),
        contract.META_FLIP: contract.format_bool(flip),
    }
    quantized = contract.META_QUANTIZATION in props
    if props.get(contract.META_QUANTIZATION) == QUANTIZATION_TAG and not all(
        p.is_file() for p in ir_paths(onnx_path)
    ):
        return False
    return quantized == int8 and all(props.get(key) == value for key, value in wanted.items())


def fetch_model(
    model: ReleasedModel,
    output_dir: Path,
    *,
    source: str | None = None,
    net_size: tuple[int, int] = DEFAULT_NET_SIZE,
    flip: bool = True,
    verify_images: Sequence[Path] | None = None,
    force: bool = False,
    int8: bool = False,
    limits: Limits = Limits(),
) -> FetchResult:
    """Obtain, unpack, import and export `model` to `output_dir/NAME.onnx` and `output_dir/NAME.pt`; with
    `int8`, NAME.onnx is the int8 model of `export.quantize.quantize_int8` (NNCF: its IR NAME.xml + NAME.bin
    beside it; onnxruntime QDQ where the OpenVINO EP cannot run: one file).

    `limits` bound the download and the unpacked archive. Skips the import and export when both files are up to date (`is_up_to_date`) unless `force`. Raises
    `WeightsError`, `model.checkpoint.CheckpointError` (not a monoResMatch checkpoint: the importer's list of
    missing / extra / mis-shaped variables), `export.onnx_export.ExportError` and `ImportError` (no TensorFlow).
    """
    from export.onnx_export import export_model
    from export.options import resolve_deconv
    from export.quantize import resolve_backend
    from model.tf_import.importer import write_imported_checkpoint

    cache = cache_root()
    artefact = obtain(model, source, cache, limits)
    onnx_path, pt_path = output_dir / f"{model.name}.onnx", output_dir / f"{model.name}.pt"
    if not force and is_up_to_date(onnx_path, pt_path, artefact.sha256, net_size, flip, int8):
        return FetchResult(onnx_path, pt_path, artefact.sha256, artefact.origin)
    (cache / "work").mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"{model.name}-", dir=cache / "work") as work:
        prefix = locate_checkpoint(unpack(artefact, Path(work), limits), artefact.origin)
        with atomic_path(pt_path, suffix=".pt") as pt_tmp:
            write_imported_checkpoint(
                prefix,
                pt_tmp,
                dataset="kitti",
                trained_on=model.title,
                source=f"mrm-weights {model.name} from {artefact.origin}",
                train_config={
                    "baseline_m": model.baseline_m,
                    "focal_ratio": model.focal_ratio,
                    "source_sha256": artefact.sha256,
                },
            )
            fp32_path = Path(work) / "fp32.onnx" if int8 else onnx_path
            report = export_model(
                fp32_path,
                checkpoint=pt_tmp,
                net_size=net_size,
                flip=flip,
                verify_images=verify_images,
                extra_metadata={META_SOURCE_SHA256: artefact.sha256},
                deconv=resolve_deconv("auto", resolve_backend("auto") if int8 else None),
            )
            if int8:  # NNCF where the OpenVINO EP runs, onnxruntime's QDQ elsewhere
                from export.quantize import quantize_int8

                quantize_int8(fp32_path, onnx_path, evaluation_images=verify_images)
    return FetchResult(onnx_path, pt_path, artefact.sha256, artefact.origin, report=report)
