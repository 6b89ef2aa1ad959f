"""`mrm-weights` on archives made here, served from a local HTTP server on 127.0.0.1 (never the internet).

- A TF1 checkpoint with all 110 variables, written by TensorFlow as the reference's `main.py` does (the golden
  recipe weights of tests/model/tf_import), zipped as the authors would ship it, fetched from a mirror URL:
  the ONNX's disparity equals the TF graph's; a second fetch is a cache hit (no request); the service reports
  `mrm.source_sha256` in `/v1/model`.
- The Drive route (gdown) against the same server, a download resumed with a Range request, and the failures:
  a truncated archive, a zip without a checkpoint, HTTP 404, no network, missing / extra variables. Each exits 1
  with one line and leaves no file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import tarfile
import threading
import zipfile
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from PIL import Image

import export.weights as weights
from export.onnx_export import KITTI_BASELINE_M, KITTI_FOCAL_RATIO
from export.weights_cli import main
from export.weights_registry import BY_NAME, MODELS
from model.checkpoint import read_checkpoint
from model.tf_import.importer import expected_variables
from tests.conftest import KITTI_LEFT, REPO, ModuleDir
from tests.model.tf_import.test_importer import DISP_TOL, STEP, TfNetwork
from tests.openvino_ep import OPENVINO_EXPECTED
from tests.oracles.postprocess_np import post_process_disparity
from tests.service.conftest import start_server

NAME = "cs_kitti"
NET_SIZE = (64, 128)
PAYLOAD = b"monoResMatch test archive " * 4096  # ~100 kB for the download-only tests


class FakeServer:
    """A local HTTP server: GET of `files[path]` (with `Range: bytes=N-`), 404 otherwise; logs every request."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.requests: list[tuple[str, str | None]] = []
        self.cut_once: set[str] = set()  # paths whose next response stops halfway (Content-Length is kept)
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                owner.requests.append((self.path, self.headers.get("Range")))
                body = owner.files.get(self.path)
                if body is None:
                    self.send_error(404, "Not Found")
                    return
                start = (
                    int(self.headers["Range"].split("=")[1].rstrip("-")) if self.headers.get("Range") else 0
                )
                self.send_response(206 if start else 200)
                self.send_header("Content-Type", "application/zip")
                self.send_header("Content-Length", str(len(body) - start))
                if start:
                    self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
                self.end_headers()
                if self.path in owner.cut_once:
                    owner.cut_once.discard(self.path)
                    self.wfile.write(body[start : len(body) // 2])
                    self.close_connection = True
                    return
                self.wfile.write(body[start:])

            def log_message(self, format: str, *args: object) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def add(self, path: str, body: bytes) -> str:
        self.files[path] = body
        return self.base_url + path

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=10)


@pytest.fixture
def server() -> Iterator[FakeServer]:
    fake = FakeServer()
    yield fake
    fake.close()


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(weights, "_RETRIES", 1)  # keep failing downloads short
    return tmp_path / "xdg" / "monoresmatch"


def zip_folder(folder: Path, arcname: str, compression: int = zipfile.ZIP_STORED) -> bytes:
    """The folder's files under `arcname/`, plus macOS debris, as an archive tool would write them."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression) as archive:
        for item in sorted(folder.iterdir()):
            archive.write(item, f"{arcname}/{item.name}")
        archive.writestr(f"__MACOSX/{arcname}/._model-1.index", b"\0" * 64)
    return buffer.getvalue()


def files_under(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")) if folder.exists() else []


def run_fetch(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = main(["fetch", *args])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_failure(code: int, err: str, *needles: str) -> None:
    assert code == 1
    lines = [line for line in err.splitlines() if line.startswith("mrm-weights: error: ")]
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]


# ------------------------------------------------------------------------------ TF checkpoints made here

_WRITE_SMALL_TF1 = """
import json, os, sys
import tensorflow as tf
tf1 = tf.compat.v1
tf1.disable_v2_behavior()
job = json.loads(sys.argv[1])
with tf.Graph().as_default(), tf1.Session() as sess:
    for name, shape in job["variables"]:
        tf1.get_variable(name, shape=shape, dtype=tf.float32, initializer=tf1.zeros_initializer())
    saver = tf1.train.Saver()
    sess.run(tf1.global_variables_initializer())
    saver.save(sess, os.path.join(job["dir"], "model"), global_step=job["step"])
"""
EXTRA = "monoResMatch/Disparity_Refinement/r_res3/weights"


def _python(code: str, argument: str) -> None:
    python_path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", "PYTHONPATH": python_path}
    done = subprocess.run(
        [sys.executable, "-c", code, argument], cwd=REPO, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.fixture(scope="module")
def partial_checkpoint(module_dir: ModuleDir) -> Path:
    """A TF1 checkpoint with one model variable (of the right shape) and one that is not the model's."""
    folder = module_dir("partial") / "CS_K"
    folder.mkdir()
    name, variable = next(iter(expected_variables().items()))
    job = {
        "dir": str(folder),
        "step": STEP,
        "variables": [[name, list(variable.tf_shape)], [EXTRA, [3, 3, 34, 1]]],
    }
    _python(_WRITE_SMALL_TF1, json.dumps(job))
    return folder


@pytest.fixture(scope="module")
def full_checkpoint(module_dir: ModuleDir) -> Iterator[Path]:
    """All 110 variables with the golden recipe's values, written by TensorFlow as `main.py` does."""
    folder = module_dir("full") / "CS_K"
    folder.mkdir()
    code = "import sys; from tests.model.tf_import.test_importer import write_tf1_checkpoints as w; w(sys.argv[1])"
    _python(code, json.dumps([{"dir": str(folder), "variant": "full", "adam": False}]))
    yield folder
    shutil.rmtree(folder.parent)  # ~170 MB


# ------------------------------------------------------------------------------------------- the registry


def test_list_shows_the_eight_released_models_with_scores_and_licence(capsys) -> None:
    assert main(["list"]) == 0
    text = capsys.readouterr().out
    assert len(MODELS) == 8 and len({m.drive_id for m in MODELS}) == 8
    for model in MODELS:
        assert f"{model.name}  ({model.title})" in text and model.drive_id in text
    assert "Licence: The authors give no licence" in text and "CC BY-NC-SA 3.0" in text
    assert "Abs Rel 0.096, Sq Rel 0.673, RMSE 4.351" in text  # CS -> K, Tables 1 and 2
    assert main(["list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [m["name"] for m in listed["models"]] == [m.name for m in MODELS]
    unscored = [m["name"] for m in listed["models"] if m["scores"] is None]
    assert unscored == ["cs_kitti_200acrt_100raw"]  # the paper has no row for it
    best = BY_NAME["cs_kitti_200acrt_500raw"].scores
    assert best is not None and (best.abs_rel, best.rmse, best.delta_1) == (0.093, 3.914, 0.901)
    assert all((m.baseline_m, m.focal_ratio) == (KITTI_BASELINE_M, KITTI_FOCAL_RATIO) for m in MODELS)


# ---------------------------------------------------------------------------------------------- download


def test_download_resumes_with_a_range_request(server: FakeServer, tmp_path: Path) -> None:
    body = np.random.default_rng(0).bytes(3 << 20)  # several of gdown's 512 KiB chunks
    url = server.add("/mirror/cs_kitti.zip", body)
    server.cut_once.add("/mirror/cs_kitti.zip")  # the first response stops after 1.5 MiB
    dest = tmp_path / "downloads" / "entry"
    weights.download_file(url, dest)
    assert dest.read_bytes() == body
    assert server.requests[0] == ("/mirror/cs_kitti.zip", None)
    path, byte_range = server.requests[-1]
    assert path == "/mirror/cs_kitti.zip" and byte_range is not None
    assert 0 < int(byte_range.removeprefix("bytes=").rstrip("-")) <= len(body) // 2  # went on from there
    assert files_under(dest.parent) == ["entry"]  # the .part was renamed


def test_cache_hit_sends_no_request_and_a_changed_entry_is_downloaded_again(
    server: FakeServer, cache: Path
) -> None:
    model = BY_NAME[NAME]
    url = server.add("/cs_kitti.zip", PAYLOAD)
    first = weights.download_cached(model, url, cache)
    assert first.sha256 == hashlib.sha256(PAYLOAD).hexdigest() and len(server.requests) == 1
    assert weights.download_cached(model, url, cache) == first and len(server.requests) == 1
    first.path.write_bytes(PAYLOAD[:-1] + b"!")  # damaged on disk: the sha256 no longer matches
    assert weights.download_cached(model, url, cache) == first and len(server.requests) == 2
    assert first.path.read_bytes() == PAYLOAD


def test_drive_route_goes_through_gdown(
    server: FakeServer, cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = BY_NAME[NAME]
    server.add(f"/uc?id={model.drive_id}", PAYLOAD)
    monkeypatch.setattr(weights, "DRIVE_DOWNLOAD_URL", server.base_url + "/uc?id={id}")
    artefact = weights.obtain(model, None, cache)
    assert artefact.path.read_bytes() == PAYLOAD and artefact.origin == model.drive_url
    assert server.requests == [(f"/uc?id={model.drive_id}", None)]
    assert artefact.path.with_name(artefact.path.name + ".sha256").read_text().strip() == artefact.sha256


def test_a_drive_id_that_is_no_file_is_fetched_as_a_folder(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """gdown's folder download itself needs Google Drive; here it writes what it would, as gdown does."""
    model = BY_NAME[NAME]

    def not_a_file(url: str, dest: Path, *, drive: bool = False, max_bytes: int = 0) -> None:
        raise weights._NotAFile("Failed to retrieve file url")

    def folder(folder_id: str, dest: Path, max_bytes: int = 0) -> None:
        assert folder_id == model.drive_id
        (dest / "CS_K").mkdir(parents=True)
        (dest / "CS_K" / "checkpoint").write_text(f'model_checkpoint_path: "model-{STEP}"\n')

    monkeypatch.setattr(weights, "download_file", not_a_file)
    monkeypatch.setattr(weights, "download_drive_folder", folder)
    artefact = weights.obtain(model, None, cache)
    assert artefact.path.is_dir() and artefact.sha256 == weights.sha256_of(artefact.path)
    assert weights.obtain(model, None, cache) == artefact  # cached: the folder is not fetched again


# --------------------------------------------------------------------------------------------- failures


def test_no_network_names_the_drive_url_and_the_source_route(
    cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    monkeypatch.setattr(weights, "DRIVE_DOWNLOAD_URL", f"http://127.0.0.1:{port}/uc?id={{id}}")
    code, _, err = run_fetch(capsys, NAME, "--output-dir", str(tmp_path / "models"))
    model = BY_NAME[NAME]
    assert_one_line_failure(
        code, err, "cannot reach 127.0.0.1 (Connection refused)", model.drive_url, "--source FILE"
    )
    assert files_under(tmp_path / "models") == [] and files_under(cache / "downloads") == []


def test_http_404_fails_with_one_line(server: FakeServer, cache: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "models"
    code, _, err = run_fetch(
        capsys, NAME, "--source", server.base_url + "/gone.zip", "--output-dir", str(out)
    )
    assert_one_line_failure(code, err, f"HTTP 404 Not Found for {server.base_url}/gone.zip")
    assert files_under(out) == [] and files_under(cache / "downloads") == []


def test_truncated_archive_fails_and_leaves_the_cache_clean(
    server: FakeServer, cache: Path, tmp_path: Path, capsys
) -> None:
    folder = tmp_path / "CS_K"
    folder.mkdir()
    (folder / "checkpoint").write_text(f'model_checkpoint_path: "model-{STEP}"\n')
    for suffix in ("index", "data-00000-of-00001"):
        (folder / f"model-{STEP}.{suffix}").write_bytes(np.random.default_rng(1).bytes(1 << 16))
    archive = zip_folder(folder, "CS_K")
    url = server.add("/CS_K.zip", archive[: len(archive) // 2])
    out = tmp_path / "models"
    code, _, err = run_fetch(capsys, NAME, "--source", url, "--output-dir", str(out))
    assert_one_line_failure(code, err, f"{url} is not a zip or tar archive", "removed from the cache")
    assert files_under(out) == [] and files_under(cache / "downloads") == []


def test_zip_without_a_checkpoint_fails(server: FakeServer, cache: Path, tmp_path: Path, capsys) -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("CS_K/README.txt", "no weights here")
    url = server.add("/empty.zip", buffer.getvalue())
    out = tmp_path / "models"
    code, _, err = run_fetch(capsys, NAME, "--source", url, "--output-dir", str(out))
    assert_one_line_failure(code, err, "holds no TensorFlow checkpoint (checkpoint + model-N.index")
    assert files_under(out) == [] and files_under(cache / "work") == []


def test_checkpoint_with_missing_and_extra_variables_is_refused(
    server: FakeServer, cache: Path, tmp_path: Path, partial_checkpoint: Path, capsys
) -> None:
    url = server.add("/CS_K.zip", zip_folder(partial_checkpoint, "CS_K", zipfile.ZIP_DEFLATED))
    out = tmp_path / "models"
    code, _, err = run_fetch(capsys, NAME, "--source", url, "--output-dir", str(out))
    assert_one_line_failure(
        code, err, f"model-{STEP} is not a monoResMatch checkpoint: missing 109: ", f"; extra 1: {EXTRA}"
    )
    assert files_under(out) == [] and files_under(cache / "work") == []


# ------------------------------------------------------------------------------- unpack and locate


def test_tar_and_folder_sources_are_unpacked_and_located(tmp_path: Path) -> None:
    folder = tmp_path / "release" / "log" / "CS_K"
    folder.mkdir(parents=True)
    for name in (f"model-{STEP}.index", f"model-{STEP}.data-00000-of-00001", "model-150000.index"):
        (folder / name).write_bytes(b"x")
    (folder / "checkpoint").write_text(f'model_checkpoint_path: "/home/authors/log/CS_K/model-{STEP}"\n')
    tar_path = tmp_path / "release.tar.gz"
    with tarfile.open(tar_path, "w:gz") as archive:
        archive.add(tmp_path / "release", "release")
    work = tmp_path / "work"
    work.mkdir()
    for source in (tar_path, tmp_path / "release"):
        artefact = weights.Artefact(source, weights.sha256_of(source), source.name, cached=False)
        found = weights.locate_checkpoint(weights.unpack(artefact, work), source.name)
        assert found.name == f"model-{STEP}" and found.parent.name == "CS_K"
    (folder / "checkpoint").unlink()  # two prefixes and no `checkpoint` file to choose
    with pytest.raises(weights.WeightsError, match="several TensorFlow checkpoints"):
        weights.locate_checkpoint(tmp_path / "release", "release")
    (folder / "model-150000.index").unlink()
    (folder / f"model-{STEP}.data-00000-of-00001").unlink()
    with pytest.raises(
        weights.WeightsError, match=rf"model-{STEP}\.index has no model-{STEP}\.data-\* shard"
    ):
        weights.locate_checkpoint(tmp_path / "release", "release")


# ------------------------------------------------------------------------------------ the whole path


def _tf_reference(prefix: Path, rgb: np.ndarray) -> np.ndarray:
    """The TF graph (tests/model/tf_import) on the checkpoint's own tensors, on [I, fliplr(I)], blended as the
    reference's `post_process_disparity`: what the ONNX must give for `rgb` at the network size."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf

    reader = tf.train.load_checkpoint(str(prefix))
    tensors = {name: reader.get_tensor(name) for name in expected_variables()}
    x = rgb.astype(np.float32) / 255.0
    batch = np.stack([x, x[:, ::-1]])
    refined = TfNetwork(tf, tensors)(batch)["r_res0"][..., 0]
    assert refined.min() > 1.0  # heads biased to ~4 px: nothing clipped, the comparison says something
    return post_process_disparity(refined)


def _props(path: Path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def _check_int8_fetch(capsys, url: str, int8: Path, options: list[str], sha: str) -> None:
    """`--quantize int8` into `int8`: the IR beside the ONNX where the OpenVINO EP runs (NNCF), one QDQ file
    elsewhere; the same provenance; up to date only as int8."""
    quantize = ["--output-dir", str(int8), *options, "--quantize", "int8"]
    suffixes = (".bin", ".onnx", ".pt", ".xml") if OPENVINO_EXPECTED else (".onnx", ".pt")
    code, stdout, err = run_fetch(capsys, NAME, "--source", url, *quantize)
    assert code == 0, err
    assert files_under(int8) == sorted(f"{NAME}{suffix}" for suffix in suffixes)
    int8_props = {p.key: p.value for p in onnx.load(str(int8 / f"{NAME}.onnx")).metadata_props}
    assert int8_props["mrm.source_sha256"] == sha and "int8" in int8_props["mrm.quantization"]
    code, stdout, err = run_fetch(capsys, NAME, "--source", url, *quantize)
    assert code == 0 and "up to date" in stdout, err
    code, stdout, err = run_fetch(capsys, NAME, "--source", url, "--output-dir", str(int8), *options)
    assert (
        code == 0 and "up to date" not in stdout and "mrm.quantization" not in _props(int8 / f"{NAME}.onnx")
    )


@pytest.mark.slow
def test_fetch_from_a_mirror_gives_the_tf_networks_disparity(
    server: FakeServer, cache: Path, tmp_path: Path, full_checkpoint: Path, capsys
) -> None:
    archive = zip_folder(full_checkpoint, "CS_K")
    url = server.add("/mirror/CS_K.zip", archive)
    verify = tmp_path / "verify"
    verify.mkdir()
    shutil.copy(KITTI_LEFT, verify / KITTI_LEFT.name)
    out = tmp_path / "models"
    options = ["--net-size", f"{NET_SIZE[0]}x{NET_SIZE[1]}", "--verify-images", str(verify)]
    code, stdout, err = run_fetch(capsys, NAME, "--source", url, "--output-dir", str(out), *options)
    assert code == 0, err
    assert files_under(out) == [f"{NAME}.onnx", f"{NAME}.pt"] and len(server.requests) == 1
    assert f"wrote {out / NAME}.onnx and {out / NAME}.pt" in stdout

    sha = hashlib.sha256(archive).hexdigest()
    props = {
        p.key: p.value for p in onnx.load(str(out / f"{NAME}.onnx"), load_external_data=False).metadata_props
    }
    assert props["mrm.trained"] == "true" and props["mrm.source_sha256"] == sha
    assert props["mrm.source"] == f"mrm-weights {NAME} from {url}"
    assert float(props["mrm.train_baseline_m"]) == KITTI_BASELINE_M
    assert float(props["mrm.train_focal_ratio"]) == KITTI_FOCAL_RATIO
    payload = read_checkpoint(out / f"{NAME}.pt")
    assert payload["trained"] is True and payload["train_config"]["trained_on"] == "Cityscapes -> KITTI"

    rgb = np.asarray(Image.open(KITTI_LEFT).convert("RGB").resize(NET_SIZE[::-1], Image.BILINEAR))
    session = ort.InferenceSession(str(out / f"{NAME}.onnx"), providers=["CPUExecutionProvider"])
    (disparity,) = session.run(["disparity"], {"image": rgb[None]})
    expected = _tf_reference(full_checkpoint / f"model-{STEP}", rgb)
    assert disparity.shape == (1, *NET_SIZE)
    assert np.abs(disparity[0] - expected).max() <= DISP_TOL

    # Again into another folder: the archive comes from the cache (no request), the export is redone (without
    # flip averaging: half the work).
    again = ["--output-dir", str(tmp_path / "again"), "--no-flip"]
    code, _, err = run_fetch(capsys, NAME, "--source", url, *again, *options)
    assert code == 0, err
    assert len(server.requests) == 1 and files_under(tmp_path / "again") == [f"{NAME}.onnx", f"{NAME}.pt"]
    # int8 into a third folder (where the OpenVINO EP runs; elsewhere refused in one line, nothing written).
    _check_int8_fetch(capsys, url, tmp_path / "int8", options, sha)

    # Again into the first folder: up to date, nothing requested or rewritten.
    mtime = (out / f"{NAME}.onnx").stat().st_mtime_ns
    code, stdout, err = run_fetch(capsys, NAME, "--source", url, "--output-dir", str(out), *options)
    assert code == 0 and "up to date" in stdout, err
    assert len(server.requests) == 1 and (out / f"{NAME}.onnx").stat().st_mtime_ns == mtime

    # The service reports where the weights came from.
    served = start_server(tmp_path, "--model", str(out / f"{NAME}.onnx"), "--provider", "cpu")
    try:
        served.wait_until("/readyz", 200)
        info = httpx.get(f"{served.base_url}/v1/model", timeout=10).json()
    finally:
        served.stop()
    assert info["trained"] is True and info["warning"] is None
    assert (
        info["metadata"]["mrm.source_sha256"] == sha and info["metadata"]["mrm.source"] == props["mrm.source"]
    )
