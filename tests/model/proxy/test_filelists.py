"""Image and training file lists (model/proxy/filelists.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.proxy.filelists import (
    StereoPair,
    pairs_with_proxies,
    parse_pair_list,
    proxy_relpath,
    read_pair_list,
    train_list_line,
    write_train_list,
)


@pytest.mark.parametrize(
    ("image", "proxy"),
    [
        (
            "2011_09_26/drive_0001_sync/image_02/data/0000000116.jpg",
            "2011_09_26/drive_0001_sync/image_02/data/0000000116.png",
        ),
        (
            "leftImg8bit/train/aachen/aachen_000000_000019_leftImg8bit.png",
            "leftImg8bit/train/aachen/aachen_000000_000019_leftImg8bit.png",
        ),
        ("a/b.c/noext", "a/b.c/noext.png"),
        ("x.tar.jpeg", "x.tar.png"),
    ],
)
def test_proxy_relpath_replaces_the_extension(image: str, proxy: str) -> None:
    assert proxy_relpath(image) == proxy


def test_parse_skips_comments_and_extra_columns() -> None:
    lines = ["# KITTI\n", "\n", "a/l.jpg a/r.jpg\n", "  b/l.png   b/r.png  extra column\n"]
    assert parse_pair_list(lines) == [StereoPair("a/l.jpg", "a/r.jpg"), StereoPair("b/l.png", "b/r.png")]


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("lonely.png", "expected 'LEFT RIGHT'"),
        ("/a.png b.png", "relative"),
        ("a.png x/../../b.png", "relative"),
    ],
)
def test_parse_errors_name_the_line(line: str, message: str) -> None:
    with pytest.raises(ValueError, match=rf"list\.txt:2: .*{message}"):
        parse_pair_list(["ok/l.png ok/r.png", line], source="list.txt")


def test_train_list_round_trip(tmp_path: Path) -> None:
    pairs = [StereoPair("s/image_02/data/1.jpg", "s/image_03/data/1.jpg"), StereoPair("c/l.png", "c/r.png")]
    assert (
        train_list_line(pairs[0])
        == "s/image_02/data/1.jpg s/image_03/data/1.jpg s/image_02/data/1.png s/image_03/data/1.png"
    )
    out = tmp_path / "lists" / "train.txt"
    write_train_list(out, pairs)
    assert out.read_text() == "".join(train_list_line(p) + "\n" for p in pairs)
    assert [p.name for p in out.parent.iterdir()] == ["train.txt"]
    for line in out.read_text().splitlines():
        cols = line.split(" ")
        assert len(cols) == 4 and not any(c.startswith("/") for c in cols)
    assert read_pair_list(out) == pairs  # a training list is also a valid image list (first two columns)


def test_pairs_with_proxies(tmp_path: Path) -> None:
    pairs = [StereoPair("a/l.jpg", "a/r.jpg"), StereoPair("b/l.jpg", "b/r.jpg")]
    for rel in ("a/l.png", "a/r.png", "b/l.png"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x")
    assert pairs_with_proxies(pairs, tmp_path) == pairs[:1]
