"""Reduced precision against fp32 on real images: the exported graph through OpenVINO with bf16 inference
precision, and the NNCF int8 model of `export.quantize` through OpenVINO (its only provider) with what NNCF left
float in bf16 (the service's default on AMX CPUs) and in f32.

Error per image: mean |d - d_fp32| / mean |d_fp32| (the "mean relative" error), d_fp32 from onnxruntime's CPU
EP in float32 on the same graph. Tolerances below.

No trained weights exist yet, so the network is RANDOM, and its activations are distributed unlike a trained
network's: these figures say that the reduced-precision paths compute the same function, not how a trained model
fares; re-measure when trained weights exist. The weights are the golden test's recipe (tests/model/test_golden.py:
He-normal weights, disparity heads biased to 4 px), not the default initialisation: the default init's zero head
biases give disparities of ~0.01 px, on which a relative error measures rounding noise against nearly nothing.

The single-pass model (`flip=False`) at the served net size 384x1280 is used: half the work of the flip model and
the same arithmetic (bf16 index precision problems only show past 256 columns, so a small net size would hide
them). Calibration images (KITTI 2015 left/right, KITTI object 000000) and evaluation images (KITTI object 000001
and 000002) are disjoint. Slow: one export at full size, one int8 calibration.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from benchmarks import latency as bench
from service.contract import INPUT_NAME, OUTPUT_NAME
from tests.conftest import DATA, KITTI_LEFT, KITTI_RIGHT, ModuleDir
from tests.openvino_ep import requires_openvino

pytestmark = pytest.mark.slow

#: bf16 keeps 8 significant bits (relative step 2^-8 = 0.4 %); the limit for the served default is 1 %.
BF16_TOLERANCE = 0.01
#: The same limit for int8: a configuration that misses it must not be served by default.
INT8_TOLERANCE = 0.01
NET_SIZE = (384, 1280)
OBJECTS = DATA / "kitti_object_lidar_sample" / "training" / "image_2"
CALIBRATION = (KITTI_LEFT, KITTI_RIGHT, OBJECTS / "000000.png")
EVALUATION = (OBJECTS / "000001.png", OBJECTS / "000002.png")
THREADS = len(os.sched_getaffinity(0))


@pytest.fixture(scope="module")
def fp32_model(module_dir: ModuleDir) -> Path:
    from benchmarks.recipe import write_recipe_checkpoint
    from export.onnx_export import export_model

    missing = [p for p in (*CALIBRATION, *EVALUATION) if not p.is_file()]
    if missing:
        pytest.fail(f"real test data missing: {missing[0]}")
    folder = module_dir("precision")
    write_recipe_checkpoint(folder / "recipe.pt")
    path = folder / "fp32-noflip.onnx"
    export_model(
        path, checkpoint=folder / "recipe.pt", net_size=NET_SIZE, flip=False, verify_images=[KITTI_LEFT]
    )
    return path


@pytest.fixture(scope="module")
def int8_model(fp32_model: Path) -> Path:
    from export.quantize import quantize_model

    path = fp32_model.with_name("int8-noflip.onnx")
    quantize_model(fp32_model, path, list(CALIBRATION), list(EVALUATION))
    return path


@pytest.fixture(scope="module")
def references(fp32_model: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(image, fp32 CPU EP disparity) for each evaluation image."""
    images = [bench.read_image(p) for p in EVALUATION]
    return [(image, bench.reference_disparity(fp32_model, image, THREADS)) for image in images]


def errors_on(model: Path, provider: str, hint: str | None, references: list) -> list[float]:
    """Mean relative error of each evaluation image on (provider, OpenVINO precision hint)."""
    assert provider in bench_providers(), f"{provider} is not available in this onnxruntime build"
    session = bench.make_session(model, provider, hint, THREADS)
    errors = []
    for image, ref in references:
        (disp,) = session.run([OUTPUT_NAME], {INPUT_NAME: image[None]})
        errors.append(bench.relative_error(np.asarray(disp)[0], ref)[0])
    return errors


def bench_providers() -> list[str]:
    from service.engine.openvino import available_providers

    return available_providers()


@requires_openvino
def test_openvino_bf16_matches_fp32(fp32_model: Path, references: list) -> None:
    """The served default on AMX CPUs. Before the integer-column warp (model/layers.py) this crashed: bf16
    column positions cannot hold integers past 256."""
    errors = errors_on(fp32_model, bench.OPENVINO_EP, "bf16", references)
    assert max(errors) <= BF16_TOLERANCE, f"mean relative errors {errors} > {BF16_TOLERANCE}"


@requires_openvino
def test_openvino_fp32_is_exact_to_rounding(fp32_model: Path, references: list) -> None:
    errors = errors_on(fp32_model, bench.OPENVINO_EP, "f32", references)
    assert max(errors) < 1e-4, errors


def test_references_are_realistic_disparities(references: list) -> None:
    """The recipe network's answer is a few px everywhere (else a relative error would mean little)."""
    for _, ref in references:
        assert 1.0 < float(np.mean(ref)) < 100.0 and float(np.min(ref)) >= 0.0


@pytest.mark.parametrize("hint", ["bf16", "f32"])
@requires_openvino
def test_int8_openvino_matches_fp32(hint: str, int8_model: Path, references: list) -> None:
    """bf16: how the service runs the int8 model on AMX CPUs (precision auto)."""
    errors = errors_on(int8_model, bench.OPENVINO_EP, hint, references)
    assert max(errors) <= INT8_TOLERANCE, f"mean relative errors {errors} > {INT8_TOLERANCE}"
    assert min(errors) > 1e-4, errors  # quantized: not the fp32 arithmetic
