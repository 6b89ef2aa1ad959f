"""`mrm-predict --shard K/N` and resume, as real processes: the shards of a run together write the unsharded
run's files byte for byte; a re-run skips what exists; `--overwrite` recomputes; failures are listed."""

from __future__ import annotations

from pathlib import Path

from tests.service.offline.conftest import run_predict, tree_bytes, write_crops

SHARDS = 3


def test_the_union_of_the_shards_is_the_unsharded_run(tmp_path: Path, model_path: Path) -> None:
    write_crops(tmp_path / "in" / "a", 4)
    write_crops(tmp_path / "in" / "b", 3, prefix="other")
    inputs = [tmp_path / "in" / "b", f"{tmp_path}/in/a/*.png"]  # not in sorted order: the listing is sorted
    whole = run_predict(*inputs, "--model", model_path, "--output-dir", tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr
    counts = []
    for k in range(SHARDS):
        done = run_predict(
            *inputs, "--model", model_path, "--output-dir", tmp_path / "sharded", "--shard", f"{k}/3"
        )
        assert done.returncode == 0, done.stderr
        counts.append(len(tree_bytes(tmp_path / "sharded")))
    assert counts == [3, 5, 7]  # 7 inputs: indices 0,3,6 / 1,4 / 2,5
    assert tree_bytes(tmp_path / "sharded") == tree_bytes(tmp_path / "whole")
    assert len(tree_bytes(tmp_path / "whole")) == 7


def test_a_rerun_skips_everything_and_overwrite_recomputes(tmp_path: Path, model_path: Path) -> None:
    write_crops(tmp_path / "in", 3)
    out = tmp_path / "out"
    args = [tmp_path / "in", "--model", model_path, "--output-dir", out]
    assert run_predict(*args).returncode == 0
    inodes = {p.name: p.stat().st_ino for p in out.iterdir()}
    again = run_predict(*args)
    assert again.returncode == 0
    assert "3 inputs in shard 0/1 of 3; 3 already done, 0 to compute" in again.stderr
    assert "wrote 0 of 0 maps" in again.stderr
    assert {p.name: p.stat().st_ino for p in out.iterdir()} == inodes  # untouched
    forced = run_predict(*args, "--overwrite")
    assert forced.returncode == 0 and "wrote 3 of 3 maps" in forced.stderr
    assert all(p.stat().st_ino != inodes[p.name] for p in out.iterdir())  # each one replaced


def test_a_shard_lists_its_failed_inputs_and_a_rerun_retries_only_them(
    tmp_path: Path, model_path: Path
) -> None:
    write_crops(tmp_path / "in", 4)
    (tmp_path / "in" / "frame04.png").write_text("not an image")  # index 4: shard 1 of 3
    out = tmp_path / "out"
    args = [tmp_path / "in", "--model", model_path, "--output-dir", out, "--shard", "1/3"]
    done = run_predict(*args)
    assert done.returncode == 1
    assert "1 of 2 inputs failed" in done.stderr
    assert done.stdout.splitlines() == [str(tmp_path / "in" / "frame04.png")]
    assert sorted(p.name for p in out.iterdir()) == ["frame01_disparity.png"]
    again = run_predict(*args)
    assert again.returncode == 1
    assert "2 inputs in shard 1/3 of 5; 1 already done, 1 to compute" in again.stderr
