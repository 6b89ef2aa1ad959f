"""`mrm-predict` on real images: files, folders and globs; bad files skipped and reported; atomic outputs."""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from service.offline.predict import main, write_atomically
from tests.service.conftest import ReferenceDisparities, Variant

PREDICT = Path(sys.executable).with_name("mrm-predict")


@pytest.fixture()
def inputs(tmp_path: Path, variants: dict[str, Variant]) -> Path:
    """A folder of good images, a nested folder for the glob, and two bad files among them."""
    folder = tmp_path / "in"
    (folder / "nested").mkdir(parents=True)
    for name in ("kitti.png", "kitti_exif6.png"):
        shutil.copy(variants[name].path, folder / name)
    shutil.copy(variants["kitti.jpg"].path, folder / "drive.jpg")
    shutil.copy(variants["small_64x20.png"].path, folder / "nested" / "small.png")
    (folder / "notes.png").write_text("not an image at all")
    jpeg = variants["kitti.jpg"].path.read_bytes()
    (folder / "nested" / "cut.jpg").write_bytes(jpeg[: len(jpeg) // 2])
    return folder


def test_folder_glob_and_file_with_bad_files_skipped(
    inputs: Path,
    tmp_path: Path,
    model_path: Path,
    variants: dict[str, Variant],
    reference: ReferenceDisparities,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "out"
    argv = [str(inputs), str(inputs / "nested" / "*.*"), str(inputs / "kitti.png")]
    status = main([*argv, "--model", str(model_path), "--output-dir", str(out), "--provider", "cpu"])
    stderr = capsys.readouterr().err
    assert status == 1  # two inputs failed
    assert f"skipped {inputs / 'notes.png'}: not an image" in stderr
    assert f"skipped {inputs / 'nested' / 'cut.jpg'}: corrupt or truncated" in stderr
    assert "wrote 4 of 6 maps" in stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "drive_disparity.png",
        "kitti_disparity.png",
        "kitti_exif6_disparity.png",
        "small_disparity.png",
    ]
    png = Image.open(out / "kitti_exif6_disparity.png")
    assert png.mode == "I;16" and png.size == (375, 1242)
    expected = reference["kitti_exif6.png"]
    ref = np.rint(np.clip(np.where(expected > 0, expected, 0) * 256, 0, 65535))
    assert np.abs(np.asarray(png).astype(np.float64) - ref).max() <= 1


def test_formats_and_quantities_name_their_files(
    inputs: Path, tmp_path: Path, model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = str(inputs / "kitti.png")
    common = ["--model", str(model_path), "--provider", "cpu"]
    out = tmp_path / "out"
    assert main([source, *common, "--output-dir", str(out), "--quantity", "depth", "--format", "npy"]) == 0
    assert main([source, *common, "--output-dir", str(out), "--format", "colormap"]) == 0
    assert main([source, *common, "--output-dir", str(out), "--format", "json", "--focal-px", "700"]) == 0
    depth = np.load(out / "kitti_depth.npy")
    assert depth.shape == (375, 1242) and depth.dtype == np.float32
    colours = Image.open(out / "kitti_disparity_colormap.png")
    assert colours.mode == "RGB" and colours.size == (1242, 375)
    assert (out / "kitti_disparity.json").read_bytes().startswith(b'{"quantity": "disparity"')
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left behind
    capsys.readouterr()


def test_the_same_stem_twice_is_reported(
    tmp_path: Path, model_path: Path, variants: dict[str, Variant], capsys: pytest.CaptureFixture[str]
) -> None:
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        shutil.copy(variants["small_64x20.png"].path, tmp_path / folder / "frame.png")
    out = tmp_path / "out"
    argv = [str(tmp_path / "a"), str(tmp_path / "b"), "--model", str(model_path), "--output-dir", str(out)]
    assert main(argv) == 1
    assert "output frame_disparity.png already written for" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["frame_disparity.png"]


def test_nothing_to_do_exits_2(tmp_path: Path, model_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main([str(tmp_path / "*.png"), "--model", str(model_path), "--output-dir", str(tmp_path / "out")])
    assert exited.value.code == 2
    assert "no input images" in capsys.readouterr().err


def test_a_missing_model_is_one_line(
    tmp_path: Path, variants: dict[str, Variant], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exited:
        main(
            [
                str(variants["kitti.png"].path),
                "--model",
                str(tmp_path / "m.onnx"),
                "--output-dir",
                str(tmp_path),
            ]
        )
    assert exited.value.code == 1
    assert capsys.readouterr().err.strip().endswith(f"model file not found: {tmp_path / 'm.onnx'}")


def test_write_atomically_leaves_the_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "map.png"
    write_atomically(target, b"first")
    with pytest.raises(TypeError):
        write_atomically(target, "not bytes")  # type: ignore[arg-type]
    assert target.read_bytes() == b"first"
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]


def test_console_script_help_and_progress(
    inputs: Path, tmp_path: Path, model_path: Path, variants: dict[str, Variant]
) -> None:
    done = subprocess.run([str(PREDICT), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "--output-dir" in done.stdout and "--quantity" in done.stdout
    out = tmp_path / "cli"
    argv = [str(PREDICT), str(inputs / "drive.jpg"), "--model", str(model_path), "--output-dir", str(out)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "1/1" in done.stderr  # the tqdm bar on stderr
    assert Image.open(io.BytesIO((out / "drive_disparity.png").read_bytes())).size == (1242, 375)
