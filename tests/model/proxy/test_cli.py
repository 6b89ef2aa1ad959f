"""mrm-proxy (model/proxy/cli.py): single pair, dataset runs, resume, atomic writes, failures, shards, args."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model import disp_io
from model.disp_io import encode_disparity, read_disparity_png
from model.proxy.cli import main
from model.proxy.sgm import SGMConfig, compute_disparity_pair

MAX_DISP = 16


def _pair_images(seed: int, h: int = 32, w: int = 72, disp: int = 5) -> tuple[np.ndarray, np.ndarray]:
    tex = np.random.default_rng(seed).integers(0, 256, (h, w + disp, 3)).astype(np.uint8)
    return np.ascontiguousarray(tex[:, :w]), np.ascontiguousarray(tex[:, disp : disp + w])


@pytest.fixture
def dataset(tmp_path: Path) -> tuple[Path, Path, list[tuple[str, str]]]:
    """A data root with 4 pairs in KITTI-like folders (one as JPEG) and its 2-column list."""
    root = tmp_path / "data"
    pairs = []
    for i in range(4):
        ext = ".jpg" if i == 3 else ".png"
        left_rel = f"2011_09_26/drive_0001_sync/image_02/data/{i:010d}{ext}"
        right_rel = f"2011_09_26/drive_0001_sync/image_03/data/{i:010d}{ext}"
        left, right = _pair_images(i)
        for rel, img in ((left_rel, left), (right_rel, right)):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(root / rel, quality=95)
        pairs.append((left_rel, right_rel))
    listing = tmp_path / "list.txt"
    listing.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return root, listing, pairs


def _run(args: list[str]) -> int:
    return main([*args, "--max-disp", str(MAX_DISP)])


def _dataset_args(root: Path, listing: Path, out: Path, *extra: str) -> list[str]:
    return ["--filenames", str(listing), "--data-root", str(root), "--output-root", str(out), *extra]


def _png(rel: str) -> str:
    return str(Path(rel).with_suffix(".png"))


def _stray_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.is_file() and p.suffix != ".png"]


def test_single_pair_writes_both_views(tmp_path: Path) -> None:
    left, right = _pair_images(7)
    Image.fromarray(left).save(tmp_path / "l.png")
    Image.fromarray(right).save(tmp_path / "r.png")
    out_l, out_r = tmp_path / "out" / "l.png", tmp_path / "out" / "r.png"
    code = _run(
        [
            str(tmp_path / "l.png"),
            str(tmp_path / "r.png"),
            "--out-left",
            str(out_l),
            "--out-right",
            str(out_r),
        ]
    )
    assert code == 0
    want_l, want_r = compute_disparity_pair(left, right, SGMConfig(max_disp=MAX_DISP))
    with Image.open(out_l) as img:
        assert img.mode == "I;16" and img.size == (72, 32)
        np.testing.assert_array_equal(np.array(img), encode_disparity(want_l))
    np.testing.assert_array_equal(read_disparity_png(out_r), encode_disparity(want_r) / np.float32(256))
    assert (read_disparity_png(out_l) > 0).mean() > 0.5


def test_single_pair_left_only_and_sgbm(tmp_path: Path) -> None:
    left, right = _pair_images(8)
    Image.fromarray(left).save(tmp_path / "l.png")
    Image.fromarray(right).save(tmp_path / "r.png")
    out_l = tmp_path / "l_disp.png"
    assert (
        _run(
            [str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out-left", str(out_l), "--matcher", "sgbm"]
        )
        == 0
    )
    want, _ = compute_disparity_pair(left, right, SGMConfig(matcher="sgbm", max_disp=MAX_DISP))
    np.testing.assert_array_equal(np.array(Image.open(out_l)), encode_disparity(want))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.png", "l_disp.png", "r.png"]


def test_single_pair_unreadable_image_fails_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "l.png").write_bytes(b"not a png")
    with pytest.raises(SystemExit) as exc:
        _run([str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out-left", str(tmp_path / "o.png")])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mrm-proxy: error:")
    assert not (tmp_path / "o.png").exists()


def test_dataset_layout_values_and_train_list(
    dataset: tuple[Path, Path, list[tuple[str, str]]], tmp_path: Path
) -> None:
    root, listing, pairs = dataset
    out = tmp_path / "proxy"
    train = tmp_path / "train.txt"
    assert _run(_dataset_args(root, listing, out, "--write-train-list", str(train))) == 0
    for left_rel, right_rel in pairs:
        assert (out / _png(left_rel)).is_file() and (out / _png(right_rel)).is_file()
    # values equal the library's on the same decoded images (PNG pair 0)
    left = np.array(Image.open(root / pairs[0][0]))
    right = np.array(Image.open(root / pairs[0][1]))
    want_l, want_r = compute_disparity_pair(left, right, SGMConfig(max_disp=MAX_DISP))
    np.testing.assert_array_equal(np.array(Image.open(out / _png(pairs[0][0]))), encode_disparity(want_l))
    np.testing.assert_array_equal(np.array(Image.open(out / _png(pairs[0][1]))), encode_disparity(want_r))
    # JPEG input: image_02/data/x.jpg -> OUT/image_02/data/x.png
    assert pairs[3][0].endswith(".jpg") and (out / pairs[3][0].replace(".jpg", ".png")).is_file()
    lines = train.read_text().splitlines()
    assert lines == [f"{a} {b} {_png(a)} {_png(b)}" for a, b in pairs]
    assert _stray_files(out) == []


def test_dataset_resumes_and_skips_finished_pairs(
    dataset: tuple[Path, Path, list[tuple[str, str]]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, listing, pairs = dataset
    out = tmp_path / "proxy"
    assert _run(_dataset_args(root, listing, out)) == 0
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    (out / _png(pairs[1][1])).unlink()  # as if the run had stopped before this pair's right view
    capsys.readouterr()
    assert _run(_dataset_args(root, listing, out)) == 0
    err = capsys.readouterr().err
    assert "3 already done, 1 to compute" in err and "1 computed, 3 skipped, 0 failed" in err
    recomputed = {out / _png(pairs[1][0]), out / _png(pairs[1][1])}  # both views of the unfinished pair
    for p, stamp in stamps.items():
        assert p in recomputed or p.stat().st_mtime_ns == stamp  # finished pairs untouched
    assert (out / _png(pairs[1][1])).is_file()
    capsys.readouterr()
    assert _run(_dataset_args(root, listing, out, "--overwrite")) == 0
    assert "0 already done, 4 to compute" in capsys.readouterr().err


def test_failed_pairs_are_reported_skipped_and_counted(
    dataset: tuple[Path, Path, list[tuple[str, str]]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, listing, pairs = dataset
    (root / pairs[0][1]).unlink()  # missing right image
    (root / pairs[2][0]).write_bytes(b"\x89PNG truncated")  # corrupt left image
    out = tmp_path / "proxy"
    assert _run(_dataset_args(root, listing, out)) == 2
    err = capsys.readouterr().err
    assert f"failed: {pairs[0][0]} {pairs[0][1]}:" in err and f"failed: {pairs[2][0]} {pairs[2][1]}:" in err
    for i, (left_rel, right_rel) in enumerate(pairs):
        done = i in (1, 3)
        assert (out / _png(left_rel)).is_file() == done and (out / _png(right_rel)).is_file() == done
    assert _stray_files(out) == []


def test_exit_status_is_capped(tmp_path: Path) -> None:
    root = tmp_path / "data"
    root.mkdir()
    listing = tmp_path / "list.txt"
    listing.write_text("".join(f"missing/{i}_l.png missing/{i}_r.png\n" for i in range(130)))
    assert _run(_dataset_args(root, listing, tmp_path / "out")) == 125


def test_interrupted_write_leaves_no_partial_png(
    dataset: tuple[Path, Path, list[tuple[str, str]]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root, listing, pairs = dataset
    out = tmp_path / "proxy"
    real_save = Image.Image.save

    def crash_mid_write(self: Image.Image, fp: object, *args: object, **kwargs: object) -> None:
        assert hasattr(fp, "write")
        fp.write(b"\x89PNG\r\n\x1a\n partial")
        raise OSError("disk full")

    monkeypatch.setattr(disp_io.Image.Image, "save", crash_mid_write)
    assert _run(_dataset_args(root, listing, out)) == 4
    assert list(out.rglob("*.png")) == [] and _stray_files(out) == []  # no PNG, no temporary file
    monkeypatch.setattr(disp_io.Image.Image, "save", real_save)
    assert _run(_dataset_args(root, listing, out)) == 0
    assert len(list(out.rglob("*.png"))) == 2 * len(pairs)


def test_shards_split_the_list_without_overlap(
    dataset: tuple[Path, Path, list[tuple[str, str]]], tmp_path: Path
) -> None:
    root, listing, pairs = dataset
    outs = []
    for k in range(3):
        out = tmp_path / f"shard{k}"
        assert _run(_dataset_args(root, listing, out, "--shard", f"{k}/3")) == 0
        outs.append({str(p.relative_to(out)) for p in out.rglob("*.png")})
    assert outs[0] == {_png(pairs[0][0]), _png(pairs[0][1]), _png(pairs[3][0]), _png(pairs[3][1])}
    assert outs[1] == {_png(pairs[1][0]), _png(pairs[1][1])}
    assert outs[2] == {_png(pairs[2][0]), _png(pairs[2][1])}


def test_workers_give_the_same_files(
    dataset: tuple[Path, Path, list[tuple[str, str]]], tmp_path: Path
) -> None:
    root, listing, _ = dataset
    assert _run(_dataset_args(root, listing, tmp_path / "one")) == 0
    assert _run(_dataset_args(root, listing, tmp_path / "two", "--workers", "2")) == 0
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*.png"))
    assert len(files) == 8
    for rel in files:
        np.testing.assert_array_equal(
            np.array(Image.open(tmp_path / "one" / rel)), np.array(Image.open(tmp_path / "two" / rel))
        )


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["l.png", "r.png"],
        ["l.png", "--out-left", "o.png"],
        ["l.png", "r.png", "--out-left", "o.tif"],
        ["l.png", "r.png", "--out-left", "o.png", "--filenames", "x.txt"],
        ["--filenames", "x.txt", "--data-root", "."],
        ["--filenames", "x.txt", "--data-root", ".", "--output-root", "o", "--shard", "3/3"],
        ["--filenames", "x.txt", "--data-root", ".", "--output-root", "o", "--shard", "a/b"],
        ["--filenames", "x.txt", "--data-root", ".", "--output-root", "o", "--workers", "0"],
        ["--filenames", "x.txt", "--data-root", ".", "--output-root", "o", "--out-right", "r.png"],
        ["l.png", "r.png", "--out-left", "o.png", "--max-disp", "1"],
        ["l.png", "r.png", "--out-left", "o.png", "--matcher", "bm"],
    ],
)
def test_bad_arguments_give_one_line_and_status_2(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mrm-proxy: error:")


@pytest.mark.parametrize(
    "content", ["only_one_column.png\n", "/abs/l.png /abs/r.png\n", "../up/l.png ../up/r.png\n"]
)
def test_bad_list_lines_give_one_line_and_status_2(
    content: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    listing = tmp_path / "list.txt"
    listing.write_text("# header\n\n" + content)
    with pytest.raises(SystemExit) as exc:
        main(_dataset_args(tmp_path, listing, tmp_path / "out"))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{listing}:3" in err[0]


def test_console_script_help() -> None:
    script = Path(sys.executable).with_name("mrm-proxy")
    assert script.exists(), "mrm-proxy console script not installed (pip install -e .)"
    done = subprocess.run(
        [str(script), "--help"], capture_output=True, text=True, timeout=60, env=dict(os.environ)
    )
    assert done.returncode == 0
    assert "--filenames" in done.stdout and "--shard" in done.stdout and "--write-train-list" in done.stdout
