"""`mrm-weights fetch` on hostile archives and sources: each is refused with one line that names the archive,
within bounds (download bytes, unpacked bytes, file count), leaving nothing behind.

The archives are made here and small; the bounds are lowered by the CLI's own flags where a real bomb would
take gigabytes. The URL ones come from a local HTTP server on 127.0.0.1.
"""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import limit_file_size
from tests.export.test_weights import NAME, FakeServer, assert_one_line_failure, files_under, run_fetch

WEIGHTS_CLI = Path(sys.executable).with_name("mrm-weights")


@pytest.fixture(autouse=True)
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "monoresmatch"


def _zip(members: dict[str, bytes], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def _encrypted(data: bytes) -> bytes:
    """The zip with every entry flagged encrypted (general-purpose bit 0), as `zip -P` writes it."""
    patched = bytearray(data)
    for signature, offset in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        start = 0
        while (start := patched.find(signature, start)) >= 0:
            (flags,) = struct.unpack_from("<H", patched, start + offset)
            struct.pack_into("<H", patched, start + offset, flags | 0x1)
            start += 4
    return bytes(patched)


def _fetch(capsys: pytest.CaptureFixture[str], tmp_path: Path, source: str, *flags: str) -> tuple[int, str]:
    code, _, err = run_fetch(
        capsys, NAME, "--source", source, "--output-dir", str(tmp_path / "models"), *flags
    )
    return code, err


def test_an_encrypted_zip_is_one_line_naming_it(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "locked.zip"
    path.write_bytes(_encrypted(_zip({"CS_K/checkpoint": b'model_checkpoint_path: "model-1"\n'})))
    code, err = _fetch(capsys, tmp_path, str(path))
    assert_one_line_failure(code, err, "file locked.zip is an encrypted zip", "password")
    assert "Traceback" not in err and files_under(tmp_path / "models") == []


def test_a_zip_bomb_is_refused_from_its_listing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cache: Path
) -> None:
    path = tmp_path / "bomb.zip"
    path.write_bytes(
        _zip({"CS_K/model-1.data-00000-of-00001": bytes(8 << 20)})
    )  # 8 MiB of zeros, ~8 kB zipped
    code, err = _fetch(capsys, tmp_path, str(path), "--max-unpacked-bytes", str(1 << 20))
    assert_one_line_failure(code, err, "file bomb.zip lists 8388608 bytes, over the limit of 1048576")
    assert files_under(cache / "work") == []  # nothing was written


def test_a_zip_of_too_many_files_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "many.zip"
    path.write_bytes(_zip({f"CS_K/f{i}": b"" for i in range(1001)}, zipfile.ZIP_STORED))
    code, err = _fetch(capsys, tmp_path, str(path))
    assert_one_line_failure(code, err, "file many.zip lists 1001 files, over the limit of 1000")


def test_a_tar_member_the_filter_refuses_is_named_not_called_damaged(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "escape.tar"
    with tarfile.open(path, "w") as archive:
        link = tarfile.TarInfo("CS_K/evil")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        archive.addfile(link)
    code, err = _fetch(capsys, tmp_path, str(path))
    assert_one_line_failure(
        code, err, "file escape.tar holds 'CS_K/evil', a link to an absolute path: refused"
    )
    assert "damaged" not in err and "truncated" not in err


def test_a_download_over_the_limit_stops_and_leaves_no_part(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cache: Path
) -> None:
    server = FakeServer()
    try:
        url = server.add("/big.zip", np.random.default_rng(0).bytes(3 << 20))
        code, err = _fetch(capsys, tmp_path, url, "--max-download-bytes", str(1 << 20))
    finally:
        server.close()
    assert_one_line_failure(code, err, f"{url} announces {3 << 20} bytes, over the limit of {1 << 20}")
    assert files_under(cache / "downloads") == []


def test_a_local_file_over_the_limit_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "big.zip"
    path.write_bytes(bytes(4096))
    code, err = _fetch(capsys, tmp_path, str(path), "--max-download-bytes", "1000")
    assert_one_line_failure(code, err, "big.zip: 4096 bytes, over the limit of 1000")


@pytest.mark.parametrize("kind", ["device", "fifo"])
def test_a_device_or_fifo_source_is_refused_at_once(tmp_path: Path, kind: str) -> None:
    if kind == "fifo":
        source = tmp_path / "pipe"
        os.mkfifo(source)
    else:
        source = Path("/dev/zero")
    done = subprocess.run(
        [str(WEIGHTS_CLI), "fetch", NAME, "--source", str(source), "--output-dir", str(tmp_path / "models")],
        capture_output=True,
        text=True,
        timeout=120,  # the bug was a hang: a bounded wait makes it a failure instead
        env={**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg")},
    )
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"mrm-weights: error: --source {source}: not a regular file or a folder (a device, FIFO or socket)"
    ]


def test_a_write_failure_while_unpacking_names_the_archive(tmp_path: Path) -> None:
    """A file-size limit (as a full disk or a quota would) stops the unpack: one line, naming the archive."""
    path = tmp_path / "fits.zip"
    path.write_bytes(_zip({"CS_K/model-1.data-00000-of-00001": bytes(4 << 20)}))

    done = subprocess.run(
        [str(WEIGHTS_CLI), "fetch", NAME, "--source", str(path), "--output-dir", str(tmp_path / "models")],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg")},
        preexec_fn=lambda: limit_file_size(1 << 20),
    )
    assert done.returncode == 1, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("mrm-weights: error: file fits.zip: unpacking failed: "), done.stderr
    assert "Traceback" not in done.stderr
