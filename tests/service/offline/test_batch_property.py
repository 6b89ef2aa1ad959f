"""Property: over any generated file tree (nested folders, folders named like images, symlink loops, links to
files, dangling links, empty, undecodable and huge sparse files, names with newlines, ESC and other unicode),
`mrm-predict ROOT 'ROOT/**/*.png'` finishes within the subprocess timeout, never with a traceback, writes an
output exactly for each good input, lists exactly the failed inputs, and exits by the failure rule."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from service.offline.inputs import shown
from tests.service.offline.conftest import kitti_crop, run_predict

GOOD, BAD, EMPTY, HUGE, LINK = "good", "bad", "empty", "huge", "link"  # the inputs (files)
FOLDER, IMAGE_FOLDER, LOOP, DANGLING = "folder", "image_folder", "loop", "dangling"  # not inputs
FILE_KINDS = (GOOD, BAD, EMPTY, HUGE, LINK)
#: Characters of the generated names: plain, a newline, ESC, a bidi override, accents, CJK, an emoji.
NAME_CHARS = st.sampled_from([*"abcXYZ019 -_()[]", "\n", "\x1b", "\u202e", "é", "ß", "漢", "\U0001f600"])


@dataclass(frozen=True)
class Entry:
    kind: str
    parent: int  # index into the folders made so far (0 = the root), modulo their count
    text: str  # unique over the tree: the stem of the input, so every output name is unique too


entries = st.lists(
    st.builds(
        Entry,
        kind=st.sampled_from([*FILE_KINDS, FOLDER, IMAGE_FOLDER, LOOP, DANGLING]),
        parent=st.integers(0, 5),
        text=st.text(NAME_CHARS, min_size=1, max_size=6),
    ),
    max_size=12,
    unique_by=lambda e: e.text,
)


@dataclass
class Expected:
    outputs: set[str]  # the output names the good inputs give
    failing: list[Path]  # the inputs that fail
    in_root: bool = False  # ROOT itself holds an input (else the ROOT pattern matches nothing)


def build(root: Path, tree: list[Entry], good_image: Path) -> Expected:
    """Make `tree` under `root`; returns what mrm-predict must do with it."""
    folders: list[Path] = [root]
    expected = Expected(set(), [])
    for entry in tree:
        parent = folders[entry.parent % len(folders)]
        expected.in_root |= parent == root and entry.kind in FILE_KINDS
        path = parent / f"{entry.text}.png"
        if entry.kind in (FOLDER, IMAGE_FOLDER):
            folder = path if entry.kind == IMAGE_FOLDER else parent / f"d{entry.text}"
            folder.mkdir()
            folders.append(folder)
        elif entry.kind == LOOP:
            path.symlink_to("." if len(entry.text) % 2 else "..")
        elif entry.kind == DANGLING:
            path.symlink_to(parent / "nowhere")
        elif entry.kind in (GOOD, LINK):
            if entry.kind == GOOD:
                path.write_bytes(good_image.read_bytes())
            else:
                path.symlink_to(good_image)
            expected.outputs.add(f"{entry.text}_disparity.png")
        else:
            with path.open("wb") as stream:
                stream.write(b"not an image" if entry.kind == BAD else b"")
                if entry.kind == HUGE:
                    stream.truncate(4 << 30)  # sparse: 4 GiB to stat, nothing on disk
            expected.failing.append(path)
    return expected


def expected_status(expected: Expected) -> int:
    """2 if nothing matched; else 1 if an input failed or ROOT held no input itself (a pattern matched
    nothing); else 0."""
    if not expected.outputs and not expected.failing:
        return 2
    return 1 if expected.failing or not expected.in_root else 0


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=entries)
def test_any_tree_finishes_by_the_rules(tree: list[Entry], model_path: Path) -> None:
    with tempfile.TemporaryDirectory(prefix="mrm-tree-") as scratch:
        base = Path(scratch)
        good_image = base / "pool" / "good.png"
        good_image.parent.mkdir()
        Image.fromarray(kitti_crop(0)).save(good_image)
        root, out = base / "root", base / "out"
        root.mkdir()
        expected = build(root, tree, good_image)
        done = run_predict(root, f"{root}/**/*.png", "--model", model_path, "--output-dir", out, timeout=120)
        assert "Traceback" not in done.stderr, done.stderr
        assert "\x1b" not in done.stderr and "\x1b" not in done.stdout
        assert done.returncode == expected_status(expected), done.stderr
        if done.returncode == 2:
            return
        assert {p.name for p in out.iterdir()} == expected.outputs  # no temporary, nothing for a failed input
        failing = expected.failing
        assert done.stdout.splitlines() == [shown(p) for p in sorted(failing, key=os.fsencode)]
        if failing:
            inputs = len(expected.outputs) + len(failing)
            assert f"{len(failing)} of {inputs} inputs failed" in done.stderr
