"""What defines a training run: the frozen `TrainConfig` and the paper's defaults per dataset
(docs/network.md#training-recipe).

The recipe is the paper's: Adam (TF defaults beta1 0.9, beta2 0.999, eps 1e-8), lr 1e-4 halved after the
listed steps, batch 6, 640x192 crops of the 1280x384 frame for KITTI (300k steps, halved at 180k and 240k),
512x256 crops of the 1024x512 frame for Cityscapes (150k steps, halved at 100k and 120k); CS->KITTI
fine-tuning starts from the Cityscapes weights with `--init-checkpoint` (step reset to 0).

Why frozen: the config is stored in every checkpoint (`train_config`) and `--resume` rebuilds it from there,
so nothing may change it during a run.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from model.sizes import DEFAULT_NET_SIZE, SIZE_MULTIPLE
from model.train.data import DataConfig, DatasetName

PROG = "mrm-train"

#: The paper's schedule and sizes per dataset (MRM README and `main.py`).
DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "kitti": {
        "steps": 300_000,
        "lr_halve_at": (180_000, 240_000),
        "frame_height": DEFAULT_NET_SIZE[0],
        "frame_width": DEFAULT_NET_SIZE[1],
        "crop_height": 192,
        "crop_width": 640,
    },
    "cityscapes": {
        "steps": 150_000,
        "lr_halve_at": (100_000, 120_000),
        "frame_height": 512,
        "frame_width": 1024,
        "crop_height": 256,
        "crop_width": 512,
    },
}
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a run (stored in every checkpoint as `train_config`). Paths are strings.

    Raises `ValueError` naming the command-line option for a value out of range.
    """

    filenames: str
    data_root: str
    proxy_root: str
    output_dir: str
    dataset: DatasetName = "kitti"
    steps: int = 300_000
    batch_size: int = 6  # global batch, split over the DDP processes
    crop_height: int = 192
    crop_width: int = 640
    frame_height: int = DEFAULT_NET_SIZE[0]
    frame_width: int = DEFAULT_NET_SIZE[1]
    lr: float = 1e-4
    lr_halve_at: tuple[int, ...] = (180_000, 240_000)
    device: str = "auto"
    seed: int = 0
    workers: int = 4
    save_every: int = 5000
    keep: int = 5
    log_every: int = 100
    init_checkpoint: str | None = None

    def __post_init__(self) -> None:
        positive = ("steps", "batch_size", "save_every", "keep", "log_every")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {self.workers}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"--lr must be a positive number, got {self.lr}")
        if any(step < 0 for step in self.lr_halve_at):
            raise ValueError(f"--lr-halve-at steps must be >= 0, got {self.lr_halve_at}")
        for name in ("crop_height", "crop_width"):
            if getattr(self, name) % SIZE_MULTIPLE:
                option = f"--{name.replace('_', '-')}"
                raise ValueError(f"{option} must be a multiple of {SIZE_MULTIPLE}, got {getattr(self, name)}")
        self.data_config()  # validates the dataset and the frame/crop sizes

    def data_config(self) -> DataConfig:
        return DataConfig(
            dataset=self.dataset,
            frame_height=self.frame_height,
            frame_width=self.frame_width,
            crop_height=self.crop_height,
            crop_width=self.crop_width,
            augment=True,
            seed=self.seed,
        )


#: The `TrainConfig` field names (the keys of a checkpoint's `train_config`).
CONFIG_FIELDS = frozenset(f.name for f in dataclasses.fields(TrainConfig))
