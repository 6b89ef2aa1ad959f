"""`mrm-predict` as a batch tool that finishes, run as a real process: an input that fails is one line on stderr,
the others are written, the exit status is 1 with "N of M inputs failed" and the failed inputs on stdout; sizes
are checked from stat before reading; `**` does not follow symlink loops; names are printed escaped; outputs get
the usual permissions."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from service.offline.inputs import shown
from service.settings import Settings
from tests.service.offline.conftest import run_predict, write_crops

GIB = 1 << 30


def _skipped_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("mrm-predict: skipped ")]


def test_failing_inputs_are_one_line_each_and_the_run_goes_on(tmp_path: Path, model_path: Path) -> None:
    good = write_crops(tmp_path / "in", 3)
    (tmp_path / "in" / "notes.png").write_text("not an image at all")
    with (tmp_path / "in" / "big.png").open("wb") as sparse:  # 4 GiB on paper, nothing on disk
        sparse.truncate(4 * GIB)
    out = tmp_path / "out"
    (out / "frame01_disparity.png").mkdir(parents=True)  # a directory in the way of one output
    done = run_predict(tmp_path / "in", "--model", model_path, "--output-dir", out)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr and "MemoryError" not in done.stderr
    skipped = _skipped_lines(done.stderr)
    assert len(skipped) == 3
    assert any(f"big.png: {4 * GIB} bytes exceeds --max-bytes=" in line for line in skipped)
    assert any("notes.png: not an image" in line for line in skipped)
    assert any("frame01.png: Is a directory" in line for line in skipped)
    assert "mrm-predict: 3 of 5 inputs failed" in done.stderr
    assert "wrote 2 of 5 maps" in done.stderr
    failed = [tmp_path / "in" / name for name in ("big.png", "frame01.png", "notes.png")]
    assert done.stdout.splitlines() == [str(p) for p in failed]
    written = sorted(p.name for p in out.iterdir() if p.is_file())
    assert written == [f"{p.stem}_disparity.png" for p in good if p.stem != "frame01"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_the_size_cap_defaults_to_the_services_and_is_an_option(tmp_path: Path, model_path: Path) -> None:
    (image,) = write_crops(tmp_path / "in", 1)
    size = image.stat().st_size
    done = run_predict(
        image, "--model", model_path, "--output-dir", tmp_path / "out", "--max-bytes", size - 1
    )
    assert done.returncode == 1
    assert f"{size} bytes exceeds --max-bytes={size - 1}" in done.stderr
    cap = Settings.model_fields["max_upload_bytes"].default
    with (tmp_path / "in" / "just_over.png").open("wb") as sparse:
        sparse.truncate(cap + 1)
    done = run_predict(tmp_path / "in", "--model", model_path, "--output-dir", tmp_path / "out")
    assert done.returncode == 1
    assert f"just_over.png: {cap + 1} bytes exceeds --max-bytes={cap}" in done.stderr
    assert (tmp_path / "out" / f"{image.stem}_disparity.png").is_file()


def test_an_output_dir_under_a_file_is_one_line(tmp_path: Path, model_path: Path) -> None:
    (image,) = write_crops(tmp_path / "in", 1)
    (tmp_path / "file").write_text("in the way")
    done = run_predict(image, "--model", model_path, "--output-dir", tmp_path / "file" / "out")
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(f"mrm-predict: error: cannot create {tmp_path / 'file' / 'out'}: Not a directory")


@pytest.mark.parametrize(("flag", "value"), [("--shard", "3/3"), ("--shard", "1"), ("--max-bytes", "0")])
def test_usage_errors_exit_2(tmp_path: Path, model_path: Path, flag: str, value: str) -> None:
    (image,) = write_crops(tmp_path / "in", 1)
    done = run_predict(image, "--model", model_path, "--output-dir", tmp_path / "out", flag, value)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and flag in done.stderr
    assert not (tmp_path / "out").exists()


def test_a_recursive_glob_does_not_follow_symlink_loops(tmp_path: Path, model_path: Path) -> None:
    root = tmp_path / "tree"
    write_crops(root / "a" / "b", 2)
    write_crops(root, 1, prefix="top")
    for folder in (root, root / "a", root / "a" / "b"):
        (folder / "self1").symlink_to(
            "."
        )  # two self-links a level: exponential for glob.glob(recursive=True)
        (folder / "self2").symlink_to(".")
    (root / "a" / "up").symlink_to("..")
    (root / "a" / "linked.png").symlink_to(root / "a" / "b" / "frame00.png")  # a link to a file is an input
    out = tmp_path / "out"
    done = run_predict(f"{root}/**/*.png", "--model", model_path, "--output-dir", out, timeout=120)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "frame00_disparity.png",
        "frame01_disparity.png",
        "linked_disparity.png",
        "top00_disparity.png",
    ]
    assert (out / "linked_disparity.png").read_bytes() == (out / "frame00_disparity.png").read_bytes()


def test_names_are_printed_escaped(tmp_path: Path, model_path: Path) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    forged = "x\nmrm-predict: wrote 9 of 9 maps\x1b[2J\u202e.png"
    (folder / forged).write_text("not an image")
    (folder / os.fsdecode(b"latin1-\xe9.png")).write_text("not an image")  # not UTF-8
    done = run_predict(folder, "--model", model_path, "--output-dir", tmp_path / "out")
    assert done.returncode == 1
    assert "\x1b" not in done.stderr and "\u202e" not in done.stderr and "\x1b" not in done.stdout
    assert "wrote 9 of 9" not in "\n".join(line[:20] for line in done.stderr.splitlines())
    assert len(_skipped_lines(done.stderr)) == 2
    escaped = "x\\nmrm-predict: wrote 9 of 9 maps\\x1b[2J\\u202e.png"
    assert f"skipped {folder}/{escaped}: not an image" in done.stderr
    assert done.stdout.splitlines() == [f"{folder}/latin1-\\xe9.png", f"{folder}/{escaped}"]
    assert shown(folder / forged) == f"{folder}/{escaped}"


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_outputs_get_the_umasks_permissions(tmp_path: Path, model_path: Path, umask: int) -> None:
    (image,) = write_crops(tmp_path / "in", 1)
    out = tmp_path / "out"
    done = run_predict(image, "--model", model_path, "--output-dir", out, umask=umask)
    assert done.returncode == 0, done.stderr
    mode = stat.S_IMODE((out / f"{image.stem}_disparity.png").stat().st_mode)
    assert mode == 0o666 & ~umask
