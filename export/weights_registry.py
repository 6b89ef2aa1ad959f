"""The eight models the monoResMatch authors released (TF1 checkpoints on Google Drive), torch-free.

Names, titles and Drive ids are those of the "Pretrained models" list in the README of the authors' repository
(fabiotosi92/monoResMatch-Tensorflow). The scores are the paper's (Tosi et al., CVPR 2019), copied here: KITTI
Eigen test split, depth capped at 80 m, with monodepth's flip post-processing (what `mrm-export` does unless
`--no-flip`). Why a registry in code: `mrm-weights list` and the ONNX metadata must not depend on a file beside
the clone, and the numbers are what a user compares an evaluation of the fetched model against.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from model.eval.kitti import (  # the rig all eight models were last trained on
    KITTI_BASELINE_M,
    KITTI_FOCAL_RATIO,
)

REFERENCE_REPOSITORY = "https://github.com/fabiotosi92/monoResMatch-Tensorflow"
LICENCE_NOTE = (
    "The authors give no licence for the models (no LICENSE file, no terms in their README): all rights stay "
    "with them. Use them for research, cite Tosi et al., 'Learning monocular depth estimation infusing "
    "traditional stereo knowledge', CVPR 2019, and ask the authors before redistributing or any commercial "
    "use. The training data have their own non-commercial terms (KITTI: CC BY-NC-SA 3.0; Cityscapes: its "
    "research-only licence)."
)
EVALUATION_NOTE = (
    "Paper scores: KITTI Eigen test split (697 frames), LiDAR ground truth, depth capped at 80 m, flip "
    "post-processing (mrm-export's default; --no-flip is the paper's 'no-pp')."
)


@dataclass(frozen=True)
class PaperScores:
    """One row of a table of the paper: errors (lower is better) and accuracies (higher is better)."""

    table: str
    row: str
    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    delta_1: float  # delta < 1.25
    delta_2: float  # delta < 1.25^2
    delta_3: float  # delta < 1.25^3

    def summary(self) -> str:
        return (
            f"{self.table}, {self.row}: Abs Rel {self.abs_rel:.3f}, Sq Rel {self.sq_rel:.3f}, "
            f"RMSE {self.rmse:.3f}, RMSE log {self.rmse_log:.3f}, d<1.25 {self.delta_1:.3f}, "
            f"d<1.25^2 {self.delta_2:.3f}, d<1.25^3 {self.delta_3:.3f}"
        )


@dataclass(frozen=True)
class ReleasedModel:
    """One released model: where it is, what it was trained on, what the paper reports for it."""

    name: str
    title: str  # the link text in the authors' README
    drive_id: str
    training: str
    scores: PaperScores | None  # None: the paper has no row for this model
    baseline_m: float = KITTI_BASELINE_M
    focal_ratio: float = KITTI_FOCAL_RATIO

    @property
    def drive_url(self) -> str:
        """The link of the authors' README."""
        return f"https://drive.google.com/open?id={self.drive_id}"

    def as_json(self) -> dict[str, Any]:
        return {**asdict(self), "drive_url": self.drive_url}


_CS_K = (
    "CityScapes (22,973 stereo pairs, 150k iterations) then KITTI raw Eigen train split (22,600 pairs, 300k)"
)
_SELF = "self-supervised: image reconstruction + SGM proxy labels"
_FEW = "then 5k iterations on"
_T3 = "Table 3 (few annotated samples)"


def _table3(row: str, *scores: float) -> PaperScores:
    return PaperScores(_T3, f"monoResMatch, {row}", *scores)


MODELS: tuple[ReleasedModel, ...] = (
    ReleasedModel(
        "kitti",
        "KITTI",
        "1Uw8nKX-0J3D0y8XN9wMN3lzgx9rGpdTy",
        f"KITTI raw Eigen train split (22,600 stereo pairs, 300k iterations), {_SELF}",
        PaperScores(
            "Table 1 (ablation)",
            "monoResMatch, image + SGM supervision, K",
            0.111,
            0.867,
            4.714,
            0.199,
            0.864,
            0.954,
            0.979,
        ),
    ),
    ReleasedModel(
        "cs_kitti",
        "Cityscapes -> KITTI",
        "1kM_HGcIug_a4CczYHidXvpoUFuqnLozN",
        f"{_CS_K}, {_SELF}",
        PaperScores("Tables 1 and 2", "monoResMatch, CS,K", 0.096, 0.673, 4.351, 0.184, 0.890, 0.961, 0.981),
    ),
    ReleasedModel(
        "cs_kitti_100raw",
        "Cityscapes -> KITTI 100-raw",
        "1hMf7e3Nl709SMzH1DoKAfOt4_dAgcrhw",
        f"{_CS_K}, {_SELF}; {_FEW} 100 KITTI raw frames with LiDAR depth (100-raw)",
        _table3("100", 0.098, 0.597, 3.973, 0.169, 0.895, 0.968, 0.987),
    ),
    ReleasedModel(
        "cs_kitti_200acrt",
        "Cityscapes -> KITTI 200-acrt",
        "1SxZH4TJpx7WCdearGHuWfui_DCmRbK6n",
        f"{_CS_K}, {_SELF}; {_FEW} the 200 KITTI 2015 training frames with accurate disparity (200-acrt)",
        _table3("200-acrt", 0.089, 0.575, 4.186, 0.181, 0.897, 0.964, 0.982),
    ),
    ReleasedModel(
        "cs_kitti_200acrt_100raw",
        "Cityscapes -> KITTI 200-acrt + 100-raw",
        "1PDkpgvQjKL4DefU02LcZlUmDlMZRlW0i",
        f"{_CS_K}, {_SELF}; {_FEW} 200-acrt + 100 KITTI raw frames with LiDAR depth",
        None,  # Table 3 has 200-acrt alone and with 200, 500 or 700 raw frames, and 100-raw alone
    ),
    ReleasedModel(
        "cs_kitti_200acrt_200raw",
        "Cityscapes -> KITTI 200-acrt + 200-raw",
        "10idprVLQmrcEJWNq9ea95UvPhow1Azb2",
        f"{_CS_K}, {_SELF}; {_FEW} 200-acrt + 200 KITTI raw frames with LiDAR depth",
        _table3("200-acrt + 200", 0.096, 0.573, 3.950, 0.168, 0.897, 0.968, 0.987),
    ),
    ReleasedModel(
        "cs_kitti_200acrt_500raw",
        "Cityscapes -> KITTI 200-acrt + 500-raw",
        "1C_Due2smrC1S8qZV6azLCoQY2tWO_aW0",
        f"{_CS_K}, {_SELF}; {_FEW} 200-acrt + 500 KITTI raw frames with LiDAR depth",
        _table3("200-acrt + 500", 0.093, 0.567, 3.914, 0.165, 0.901, 0.969, 0.987),
    ),
    ReleasedModel(
        "cs_kitti_200acrt_700raw",
        "Cityscapes -> KITTI 200-acrt + 700-raw",
        "1jNVCOvbhjW6HhH5h7fK2p3RKrDH868D7",
        f"{_CS_K}, {_SELF}; {_FEW} 200-acrt + 700 KITTI raw frames with LiDAR depth",
        _table3("200-acrt + 700", 0.095, 0.567, 3.942, 0.166, 0.899, 0.969, 0.987),
    ),
)
BY_NAME: dict[str, ReleasedModel] = {model.name: model for model in MODELS}


def format_listing() -> str:
    """The text `mrm-weights list` prints: one block per model, then the evaluation and licence notes."""
    blocks = []
    for model in MODELS:
        scores = model.scores.summary() if model.scores else "not reported in the paper"
        blocks.append(
            f"{model.name}  ({model.title})\n"
            f"  drive id: {model.drive_id}  ({model.drive_url})\n"
            f"  training: {model.training}\n"
            f"  paper:    {scores}"
        )
    notes = f"{EVALUATION_NOTE}\nLicence: {LICENCE_NOTE}\nSource: {REFERENCE_REPOSITORY}"
    return "\n".join(blocks) + "\n\n" + notes
