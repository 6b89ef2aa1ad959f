"""`mrm-import-tf` against TensorFlow itself .

1. TF1 checkpoints written the reference's way (`tf.compat.v1.train.Saver` in a graph with v2 behaviour
   disabled, Adam slots, beta powers, a global step created after the Saver) are imported through the CLI;
   every parameter equals its TF tensor (mapped through the table's own "spec layer" column, not through
   `model.tf_import.names`), and checkpoints with a missing / an extra / a mis-shaped variable are refused.
2. Layer semantics: TF's `conv2d`/`conv2d_transpose` on the imported weights == our `ConvReLU`/`DeconvReLU`.
3. The whole network: a TF graph written here from the spec (§0-§1: 'SAME' convs, deconvs, the sampler with
   clamped corners, the correlation) on the checkpoint's weights == our network on the imported checkpoint.
   The TF graph itself is checked against the authors' own graph (the golden arrays).

The checkpoints are written in a subprocess because `disable_v2_behavior()` is process-wide.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from benchmarks.recipe import HEADS, recipe_weights
from model.checkpoint import CheckpointError, check_state_dict, model_config_from, read_checkpoint
from model.layers import ConvReLU, DeconvReLU, correlation_1d
from model.network import MonoResMatch, build_model
from model.refinement import DisparityRefinement
from model.tf_import import importer as tf_import
from model.tf_import.names import read_variable_table
from tests.conftest import GOLDEN as GOLDEN_DIR
from tests.conftest import REPO, ModuleDir

TABLE_MD = GOLDEN_DIR / "tf_checkpoint_variables.md"
GOLDEN = GOLDEN_DIR / "case_a_128x256.npz"
STEP = 300000
STAGES = {"Stem_Block": "stem", "Disparity_Estimation": "initial", "Disparity_Refinement": "refinement"}
MISSING = "monoResMatch/Disparity_Estimation/iconv5/weights_transpose"  # updisp6, in iconv5's scope
EXTRA = "monoResMatch/Disparity_Refinement/r_res3/weights"
MISSHAPED = "monoResMatch/Stem_Block/conv2/weights"  # 4x4 as the paper's text says, instead of the code's 5x5
LAYER_TOL = 1e-5
DISP_TOL = 2e-4  # thresholds of tests/data/golden/README.md
FEATURE_TOL = 1e-4
WARPED_TOL = 1e-3
_ROW = re.compile(
    r"\|\s*\d+\s*\|\s*`([^`]+)`\s*\|\s*\[[0-9, ]+\]\s*\|\s*(\w+) \((?:conv|deconv)\) \.(weight|bias)\s*\|"
    r"\s*\[([0-9, ]+)\]"
)


def table_torch_keys() -> dict[str, tuple[str, tuple[int, ...]]]:
    """TF name -> (torch key, torch shape) from the table's "spec layer" and "PyTorch shape" columns."""
    out = {}
    for name, layer, kind, shape in _ROW.findall(TABLE_MD.read_text()):
        stage = STAGES[name.split("/")[1]]
        out[name] = (f"{stage}.{layer}.{kind}", tuple(int(v) for v in shape.split(",")))
    return out


def checkpoint_values() -> dict[str, np.ndarray]:
    """The golden recipe (SEED = 1000), except that the 10 head biases are 4 + 0.1·N(0, 1) instead of a
    constant 4, so that every variable is distinct and a mix-up of two heads would show."""
    values = recipe_weights(1000, 4.0)
    for i, name in enumerate(values):
        layer, kind = name.split("/")[-2:]
        if kind == "biases" and layer in HEADS:
            rng = np.random.default_rng(2000 + i)
            values[name] = (4.0 + 0.1 * rng.standard_normal(values[name].shape)).astype(np.float32)
    return values


def write_tf1_checkpoints(jobs_json: str) -> None:
    """Run in a fresh process: write one TF1 checkpoint per job as the reference's `main.py` does.

    job = {"dir", "variant": full|missing|extra|misshaped, "adam": bool}. Only "full" gets the values of
    `checkpoint_values()`; the others are zeros (they must be refused before any value is read).
    """
    import tensorflow as tf

    tf1 = tf.compat.v1
    tf1.disable_v2_behavior()
    table = read_variable_table(TABLE_MD.read_text())
    for job in json.loads(jobs_json):
        values = checkpoint_values() if job["variant"] == "full" else {}
        rows = [(n, s) for n, s in table if not (job["variant"] == "missing" and n == MISSING)]
        if job["variant"] == "misshaped":
            rows = [(n, (4, 4, 64, 128) if n == MISSHAPED else s) for n, s in rows]
        if job["variant"] == "extra":
            rows.append((EXTRA, (3, 3, 34, 1)))
        with tf.Graph().as_default(), tf1.Session() as sess:
            variables = {
                n: tf1.get_variable(n, shape=s, dtype=tf.float32, initializer=tf1.zeros_initializer())
                for n, s in rows
            }
            if job["adam"]:  # main.py: minimize, then the Saver, then the global step (not saved)
                loss = tf.add_n([tf.reduce_sum(tf.square(v)) for v in variables.values()])
                tf1.train.AdamOptimizer(1e-4).minimize(loss)
            saver = tf1.train.Saver(max_to_keep=5)
            tf1.Variable(0, trainable=False)
            sess.run(tf1.global_variables_initializer())
            for n, value in values.items():
                variables[n].load(value, sess)
            saver.save(sess, os.path.join(job["dir"], "model"), global_step=STEP)


def _tf() -> Any:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf  # the tf-import extra

    return tf


@pytest.fixture(scope="module")
def tf_dirs(module_dir: ModuleDir) -> Iterator[dict[str, Path]]:
    root = module_dir("tf_ckpt")
    dirs = {v: root / v for v in ("full", "missing", "extra", "misshaped")}
    jobs = [{"dir": str(d), "variant": v, "adam": v == "full"} for v, d in dirs.items()]
    code = "import sys; from tests.model.tf_import.test_importer import write_tf1_checkpoints as w; w(sys.argv[1])"
    python_path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", "PYTHONPATH": python_path}
    writer = subprocess.Popen(
        [sys.executable, "-c", code, json.dumps(jobs)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _tf()  # import TensorFlow here while the writer works
    finally:
        _, stderr = writer.communicate()
    assert writer.returncode == 0, stderr[-3000:]
    yield dirs
    shutil.rmtree(root)  # ~1 GB; pytest would keep it with the last three runs


@pytest.fixture(scope="module")
def tf_tensors(tf_dirs: dict[str, Path]) -> dict[str, np.ndarray]:
    """The 110 model tensors as TF reads them back from the written checkpoint."""
    reader = _tf().train.load_checkpoint(str(tf_dirs["full"] / f"model-{STEP}"))
    return {name: reader.get_tensor(name) for name in table_torch_keys()}


@pytest.fixture(scope="module")
def imported(tf_dirs: dict[str, Path]) -> Path:
    out = tf_dirs["full"].parent / "ckpt.pt"  # removed with the TF checkpoints
    assert (
        tf_import.main(
            [str(tf_dirs["full"] / f"model-{STEP}"), "--output", str(out), "--trained-on", "CS->K"]
        )
        == 0
    )
    return out


def load_net(path: Path) -> MonoResMatch:
    """Our network from the checkpoint file (as `load_checkpoint`, without the random initialisation)."""
    payload = read_checkpoint(path)
    with torch.device("meta"):
        net = build_model(model_config_from(payload))
    check_state_dict(net, payload["model"], str(path))
    net.load_state_dict(payload["model"], assign=True)
    return net.eval()


@pytest.fixture(scope="module")
def net(imported: Path) -> MonoResMatch:
    return load_net(imported)


# ------------------------------------------------------------------------------------------ 1. the import


def test_written_checkpoint_is_a_reference_training_checkpoint(tf_dirs: dict[str, Path]) -> None:
    names = dict(_tf().train.list_variables(str(tf_dirs["full"] / f"model-{STEP}")))
    assert len(names) == 332  # 110 model tensors + 220 Adam slots + 2 beta powers, no global step
    assert sum(n.endswith(("/Adam", "/Adam_1")) for n in names) == 220
    assert {"beta1_power", "beta2_power"} <= set(names) and "Variable" not in names


def test_every_parameter_equals_its_tf_tensor(imported: Path, tf_tensors: dict[str, np.ndarray]) -> None:
    payload = read_checkpoint(imported)
    state = payload["model"]
    keys = table_torch_keys()
    assert len(keys) == 110 and sorted(k for k, _ in keys.values()) == sorted(state)
    for name, (key, torch_shape) in keys.items():
        tf_value = torch.from_numpy(tf_tensors[name])
        expected = tf_value.permute(3, 2, 0, 1) if tf_value.ndim == 4 else tf_value
        assert tuple(state[key].shape) == torch_shape, key
        assert state[key].dtype == torch.float32 and state[key].is_contiguous(), key
        assert torch.equal(state[key], expected), f"{key} != {name}"
    # the golden README's check value of conv1/weights[0, 0, 0, :3]
    torch.testing.assert_close(
        state["stem.conv1.weight"][:3, 0, 0, 0], torch.tensor([-0.03748072, -0.05664871, 0.19596596])
    )
    assert payload["step"] == 0 and payload["trained"] is True
    assert payload["source"] == f"tf-import:model-{STEP}"
    assert payload["train_config"] == {
        "tf_checkpoint": f"model-{STEP}",
        "tf_step": STEP,
        "dataset": "kitti",
        "frame_height": 384,
        "frame_width": 1280,
        "trained_on": "CS->K",
    }


def test_directory_resolves_to_latest_checkpoint(tf_dirs: dict[str, Path]) -> None:
    assert tf_import.resolve_prefix(tf_dirs["full"]) == tf_dirs["full"] / f"model-{STEP}"
    assert (
        tf_import.resolve_prefix(tf_dirs["full"] / f"model-{STEP}.index") == tf_dirs["full"] / f"model-{STEP}"
    )
    with pytest.raises(CheckpointError, match=r"model-5\.index not found"):
        tf_import.resolve_prefix(tf_dirs["full"] / "model-5")


@pytest.mark.parametrize(
    ("variant", "message"),
    [
        ("missing", f"missing 1: {MISSING}"),
        ("extra", f"extra 1: {EXTRA}"),
        ("misshaped", f"mis-shaped 1: {MISSHAPED} [4, 4, 64, 128] (expected [5, 5, 64, 128])"),
    ],
)
def test_mismatched_checkpoint_is_refused(
    variant: str, message: str, tf_dirs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ckpt.pt"
    with pytest.raises(SystemExit) as exc:
        tf_import.main([str(tf_dirs[variant]), "--output", str(out)])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert (
        f"mrm-import-tf: error: {tf_dirs[variant] / f'model-{STEP}'} is not a monoResMatch checkpoint" in err
    )
    assert message in err, err
    assert err.count(" 1: ") == 1, err  # the one problem, and no other
    assert not out.exists()


def test_unreadable_checkpoint_is_refused(
    tf_dirs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    full = tf_dirs["full"] / f"model-{STEP}"
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "model-1.index").write_bytes(np.random.default_rng(0).bytes(4096))
    (tmp_path / "truncated").mkdir()
    truncated = tmp_path / "truncated" / f"model-{STEP}"
    truncated.with_name(f"model-{STEP}.index").write_bytes(full.with_name(f"model-{STEP}.index").read_bytes())
    with full.with_name(f"model-{STEP}.data-00000-of-00001").open("rb") as data:
        truncated.with_name(f"model-{STEP}.data-00000-of-00001").write_bytes(data.read(1 << 20))
    cases = [
        (tmp_path / "garbage" / "model-1", "cannot read TensorFlow checkpoint"),
        (truncated, "cannot read monoResMatch/"),
    ]
    for prefix, message in cases:
        with pytest.raises(SystemExit) as exc:
            tf_import.main([str(prefix), "--output", str(tmp_path / "ckpt.pt")])
        assert exc.value.code == 1
        assert f"mrm-import-tf: error: {message}" in capsys.readouterr().err
    assert not (tmp_path / "ckpt.pt").exists()


def test_check_lists_every_kind_of_problem() -> None:
    expected = tf_import.expected_variables()
    shapes: dict[str, list[int]] = {n: list(v.tf_shape) for n, v in expected.items()}
    dtypes = dict.fromkeys(shapes, "float32")
    del shapes[MISSING]
    shapes["monoResMatch/foo"] = [1]
    shapes[MISSHAPED] = [4, 4, 64, 128]
    dtypes["monoResMatch/Stem_Block/conv1/biases"] = "float16"
    shapes["conv1/weights/Adam"] = shapes["global_step"] = []
    with pytest.raises(CheckpointError) as exc:
        tf_import.check_tf_variables(shapes, dtypes, expected, "ckpt")
    assert str(exc.value) == (
        f"ckpt is not a monoResMatch checkpoint: missing 1: {MISSING}; extra 1: monoResMatch/foo; "
        f"mis-shaped 1: {MISSHAPED} [4, 4, 64, 128] (expected [5, 5, 64, 128]); "
        "not float32 1: monoResMatch/Stem_Block/conv1/biases float16"
    )


def test_missing_tensorflow_gives_install_hint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    prefix = tmp_path / "model-1"
    prefix.with_name("model-1.index").write_bytes(b"")
    monkeypatch.setitem(sys.modules, "tensorflow", None)  # makes `import tensorflow` raise ImportError
    with pytest.raises(SystemExit):
        tf_import.main([str(prefix), "--output", str(tmp_path / "ckpt.pt")])
    assert "pip install 'monoresmatch[tf-import]'" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ 2. layer semantics

# (layer kind, our module, TF scope, stride): every kind of conv and deconv in the network.
LAYERS = [
    ("conv 7x7/2", "stem.conv1", "Stem_Block/conv1", 2),
    ("conv 5x5/2", "stem.conv2", "Stem_Block/conv2", 2),
    ("conv 3x3/2", "refinement.r_conv1", "Disparity_Refinement/r_conv1", 2),
    ("conv 3x3/1", "refinement.c_conv1a", "Disparity_Refinement/c_conv1a", 1),
    ("conv 1x1/1", "stem.up_conv12", "Stem_Block/up_conv12", 1),
    ("deconv 4x4/2", "stem.up_conv1", "Stem_Block/up_conv1", 2),
    ("deconv 4x4/2 (updisp)", "initial.updisp6", "Disparity_Estimation/iconv5", 2),
    ("deconv 8x8/4", "stem.up_conv2", "Stem_Block/up_conv2", 4),
]
SIZES = [(1, 8, 12), (2, 16, 20), (1, 28, 12)]  # (B, H, W), divisible by every stride-2 conv's stride


@pytest.mark.parametrize(("kind", "module", "scope", "stride"), LAYERS, ids=[row[0] for row in LAYERS])
def test_layer_matches_tf_op(
    kind: str, module: str, scope: str, stride: int, net: MonoResMatch, tf_tensors
) -> None:
    tf = _tf()
    layer = net.get_submodule(module)
    is_deconv = kind.startswith("deconv")
    assert isinstance(layer, DeconvReLU if is_deconv else ConvReLU)
    suffix = "_transpose" if is_deconv else ""
    w = tf_tensors[f"monoResMatch/{scope}/weights{suffix}"]
    b = tf_tensors[f"monoResMatch/{scope}/biases{suffix}"]
    rng = np.random.default_rng(7)
    for batch, height, width in SIZES:
        x = rng.standard_normal((batch, height, width, layer.in_channels)).astype(np.float32)  # NHWC
        if is_deconv:
            out_shape = [batch, height * stride, width * stride, w.shape[2]]
            ref = tf.nn.conv2d_transpose(x, w, out_shape, strides=stride, padding="SAME")
        else:
            ref = tf.nn.conv2d(x, w, strides=stride, padding="SAME")
        ref = tf.nn.relu(ref + b).numpy()
        with torch.no_grad():
            ours = layer(torch.from_numpy(x).permute(0, 3, 1, 2)).permute(0, 2, 3, 1).numpy()
        assert ours.shape == ref.shape
        assert np.abs(ours - ref).max() <= LAYER_TOL, (kind, (batch, height, width))
        assert (ref > 0).mean() > 0.2  # not a dead layer: the comparison says something


# ---------------------------------------------------------------------------------- 3. the whole network


class TfNetwork:
    """monoResMatch as TF ops written from the spec (§0, §1), NHWC, weights looked up by TF variable name."""

    def __init__(self, tf: Any, weights: dict[str, np.ndarray], max_disp: int = 20) -> None:
        self.tf = tf
        self.weights = weights
        self.max_disp = max_disp

    def conv(self, x: Any, scope: str, stride: int = 1) -> Any:
        w, b = self.weights[f"monoResMatch/{scope}/weights"], self.weights[f"monoResMatch/{scope}/biases"]
        return self.tf.nn.relu(self.tf.nn.conv2d(x, w, strides=stride, padding="SAME") + b)

    def deconv(self, x: Any, scope: str, stride: int) -> Any:
        w = self.weights[f"monoResMatch/{scope}/weights_transpose"]  # [kh, kw, out, in]
        b = self.weights[f"monoResMatch/{scope}/biases_transpose"]
        batch, height, width, _ = x.shape
        out_shape = [batch, height * stride, width * stride, w.shape[2]]
        return self.tf.nn.relu(
            self.tf.nn.conv2d_transpose(x, w, out_shape, strides=stride, padding="SAME") + b
        )

    def sample(self, img: Any, x_src: Any) -> Any:
        """Bilinear sampling of img [B,H,W,C] at (x_src [B,H,W], y = row): corners floor(x), floor(x)+1 (and
        the same in y) clamped to the image, weights from the clamped corners
        (docs/network.md#bilinear-sampler)."""
        tf = self.tf
        batch, height, width, _ = img.shape
        y_src = tf.broadcast_to(tf.range(height, dtype=tf.float32)[None, :, None], x_src.shape)
        x0, y0 = tf.floor(x_src), tf.floor(y_src)
        x0c, x1c = tf.clip_by_value(x0, 0.0, width - 1.0), tf.clip_by_value(x0 + 1, 0.0, width - 1.0)
        y0c, y1c = tf.clip_by_value(y0, 0.0, height - 1.0), tf.clip_by_value(y0 + 1, 0.0, height - 1.0)
        b_idx = tf.broadcast_to(tf.range(batch)[:, None, None], x_src.shape)

        def at(yc: Any, xc: Any) -> Any:
            return tf.gather_nd(img, tf.stack([b_idx, tf.cast(yc, tf.int32), tf.cast(xc, tf.int32)], -1))

        wx0, wx1 = (x1c - x_src)[..., None], (x_src - x0c)[..., None]
        wy0, wy1 = (y1c - y_src)[..., None], (y_src - y0c)[..., None]
        return wy0 * (wx0 * at(y0c, x0c) + wx1 * at(y0c, x1c)) + wy1 * (
            wx0 * at(y1c, x0c) + wx1 * at(y1c, x1c)
        )

    def columns(self, disp: Any) -> Any:
        return self.tf.range(disp.shape[2], dtype=self.tf.float32)[None, None, :]

    def image_left(self, img: Any, disp: Any) -> Any:  # generate_image_left: sample at x - d
        return self.sample(img, self.columns(disp) - disp[..., 0])

    def image_right(self, img: Any, disp: Any) -> Any:  # generate_image_right: sample at x + d
        return self.sample(img, self.columns(disp) + disp[..., 0])

    def correlation(self, x: Any, y: Any) -> Any:
        tf, width, m = self.tf, x.shape[2], self.max_disp
        y_pad = tf.pad(y, [[0, 0], [0, 0], [m, m], [0, 0]])
        return tf.concat(
            [tf.reduce_mean(x * y_pad[:, :, k : k + width], axis=3, keepdims=True) for k in range(2 * m + 1)],
            3,
        )

    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        tf, c, d = self.tf, self.conv, self.deconv
        out: dict[str, Any] = {}
        s, e, r = "Stem_Block/", "Disparity_Estimation/", "Disparity_Refinement/"
        conv1 = c(tf.constant(image), s + "conv1", 2)
        conv2 = c(conv1, s + "conv2", 2)
        f0 = c(tf.concat([d(conv1, s + "up_conv1", 2), d(conv2, s + "up_conv2", 4)], 3), s + "up_conv12")
        out.update(conv1=conv1, conv2=conv2, up_conv12=f0)
        x = c(conv2, e + "conv_redir")
        skips = {}
        for level in (3, 4, 5, 6):
            x = c(c(x, e + f"conv{level}", 2), e + f"conv{level}_1")
            skips[level] = x
        skips.update({2: conv2, 1: conv1, 0: f0})
        feat = skips.pop(6)
        disp = c(feat, e + "disp6_loss6")
        out["disp6"] = disp
        for level in (5, 4, 3, 2, 1, 0):
            up = d(feat, e + f"upconv{level}", 2)
            updisp = d(disp, e + f"iconv{level}", 2)  # updisp(level+1) lives in iconv(level)'s scope
            feat = c(tf.concat([up, updisp, skips[level]], 3), e + f"iconv{level}")
            disp = out[f"disp{level}"] = c(feat, e + f"disp{level}_loss{level}")
        d0, d1, d2 = out["disp0"], out["disp1"], out["disp2"]
        conv1b = self.image_right(conv1, d1[..., 1:2])
        e_l = tf.abs(f0 - self.image_left(self.image_right(f0, d0[..., 1:2]), d0[..., 0:1]))
        r_conv0 = c(tf.concat([e_l, d0, f0], 3), r + "r_conv0")
        r_corr = self.correlation(c(conv1, r + "c_conv1a"), c(conv1b, r + "c_conv1b"))
        r_conv1_1 = c(tf.concat([r_corr, c(r_conv0, r + "r_conv1", 2)], 3), r + "r_conv1_1")
        r_conv2_1 = c(c(r_conv1_1, r + "r_conv2", 2), r + "r_conv2_1")
        r_res2 = c(tf.concat([r_conv2_1, d2], 3), r + "r_res2")
        upres2 = d(r_res2, r + "r_iconv1", 2)
        r_iconv1 = c(tf.concat([d(r_conv2_1, r + "r_upconv1", 2), upres2, r_conv1_1], 3), r + "r_iconv1")
        r_res1 = c(tf.concat([r_iconv1, d1], 3), r + "r_res1")
        upres1 = d(r_res1, r + "r_iconv0", 2)
        r_iconv0 = c(tf.concat([d(r_iconv1, r + "r_upconv0", 2), upres1, r_conv0], 3), r + "r_iconv0")
        r_res0 = c(tf.concat([r_iconv0, d0], 3), r + "r_res0")
        out.update(conv1b=conv1b, e_L=e_l, r_corr=r_corr, r_res0=r_res0, r_res1=r_res1, r_res2=r_res2)
        return {k: v.numpy() for k, v in out.items()}


def _nhwc(t: torch.Tensor) -> np.ndarray:
    return t.permute(0, 2, 3, 1).numpy()


def _tolerance(name: str) -> float:
    if name.startswith(("disp", "r_res")):
        return DISP_TOL
    return WARPED_TOL if name in ("conv1b", "e_L") else FEATURE_TOL


def test_tf_graph_from_spec_reproduces_authors_graph(tf_tensors: dict[str, np.ndarray]) -> None:
    """Validates `TfNetwork`: on the golden recipe it gives the authors' graph's arrays. The recipe is the
    checkpoint's values with the head biases back at the constant 4."""
    golden = np.load(GOLDEN)
    recipe = {
        name: np.full_like(value, 4.0) if name.endswith("/biases") and name.split("/")[-2] in HEADS else value
        for name, value in tf_tensors.items()
    }
    np.testing.assert_array_equal(
        np.array([np.abs(v.astype(np.float64)).sum() for v in recipe.values()], dtype=np.float32),
        golden["recipe_weight_abs_sum"],
    )
    ours = TfNetwork(_tf(), recipe)(golden["input"])
    for name, value in ours.items():
        assert np.abs(value - golden[name]).max() <= _tolerance(name), name


def test_imported_network_matches_tf_graph(net: MonoResMatch, tf_tensors: dict[str, np.ndarray]) -> None:
    image = np.random.default_rng(1).random((1, 128, 256, 3), dtype=np.float32)
    ref = TfNetwork(_tf(), tf_tensors)(image)
    x = torch.from_numpy(image).permute(0, 3, 1, 2)
    refinement = net.refinement
    assert isinstance(refinement, DisparityRefinement)
    with torch.no_grad():  # the stages of `MonoResMatch.forward`, one by one to see the intermediates
        feats = net.stem(x)
        initial = net.initial(feats)
        refined = refinement(feats, initial)
        warped = refinement.warped_inputs(feats, initial[0], initial[1])
        corr = correlation_1d(refinement.c_conv1a(feats.f1), refinement.c_conv1b(warped.conv1b), 20)
    ours = {"conv1": feats.f1, "conv2": feats.f2, "up_conv12": feats.f0}
    ours |= {"conv1b": warped.conv1b, "e_L": warped.e_l, "r_corr": corr}
    ours |= {f"disp{s}": initial[s] for s in range(7)} | {f"r_res{s}": refined[s] for s in range(3)}
    for name, value in ours.items():
        assert np.abs(_nhwc(value) - ref[name]).max() <= _tolerance(name), name
    assert ref["r_res0"].min() > 1.0  # heads biased to ~4 px: the disparities are not clipped to 0
