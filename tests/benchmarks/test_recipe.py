"""`python -m benchmarks.recipe`: the recipe's rows come from the network and equal the reference table."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.recipe import HEADS, main, network_rows, recipe_weights
from model.checkpoint import read_checkpoint
from model.tf_import.names import read_variable_table, tf_shape
from tests.conftest import GOLDEN, REPO


def test_network_rows_equal_the_reference_table() -> None:
    """The 110 (TF name, TF shape) rows, derived from the network, are tf_checkpoint_variables.md's in order."""
    table = read_variable_table((GOLDEN / "tf_checkpoint_variables.md").read_text())
    assert len(table) == 110
    assert network_rows() == table


def test_tf_shape_inverts_the_permutation() -> None:
    assert tf_shape((64, 3, 7, 7)) == (
        7,
        7,
        3,
        64,
    )  # conv1: torch (cout, cin, kh, kw) -> TF [kh, kw, cin, cout]
    assert tf_shape((32,)) == (32,)


def test_recipe_values_match_the_readme_checks() -> None:
    """The golden README's own check values for SEED = 1000, and the head biases."""
    weights = recipe_weights()
    np.testing.assert_allclose(
        weights["monoResMatch/Stem_Block/conv1/weights"][0, 0, 0, :3],
        [-0.03748072, -0.05664871, 0.19596596],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        weights["monoResMatch/Stem_Block/conv1/biases"][:3], [0.00932322, -0.00134842, -0.01097771], rtol=1e-5
    )
    heads = [n for n in weights if n.endswith("/biases") and n.split("/")[-2] in HEADS]
    assert len(heads) == 10 and all(np.all(weights[n] == 4.0) for n in heads)


def test_cli_writes_an_untrained_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sub" / "recipe.pt"
    assert main([str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    payload = read_checkpoint(out)
    assert payload["trained"] is False and payload["source"] == "golden recipe, SEED=1000"
    assert sorted(p.name for p in out.parent.iterdir()) == ["recipe.pt"]


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    blocked = subprocess.run(
        [sys.executable, "-m", "benchmarks.recipe", str(tmp_path / "file" / "x.pt")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert blocked.returncode == 1
    assert blocked.stderr.strip().count("\n") == 0 and "error: cannot write" in blocked.stderr
    usage = subprocess.run(
        [sys.executable, "-m", "benchmarks.recipe"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert usage.returncode == 2 and usage.stderr.strip().count("\n") == 0
    helped = subprocess.run(
        [sys.executable, "-m", "benchmarks.recipe", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert helped.returncode == 0 and "OUT.pt" in helped.stdout
