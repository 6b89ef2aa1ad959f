"""Training data: stereo pairs with SGM (or LiDAR) proxy disparities (docs/network.md#proxy-labels,
#training-recipe; MRM `dataloader.py`).

A list file has one sample per line, four space-separated columns: left image, right image, left proxy,
right proxy. The images are relative to `data_root`, the proxies to `proxy_root` (joined as paths; the
reference concatenates strings, so its roots had to end in '/'). Images are jpg or png (8-bit RGB); proxies
are 16-bit PNGs with value = disparity_px * 256, 0 = invalid.

Per sample, in the reference's order:

1. decode; Cityscapes only: keep the top floor(4H/5) rows (removes the car hood), of images and proxies;
2. images to float32 in [0, 1]; nearest-neighbour resize of images and proxies to the frame
   (TF1 / torch nearest: src = floor(dst * in/out), in float32);
3. proxies / 256 * frame_width / W_orig (W_orig: the proxy's width before the resize), so that they are in
   pixels of the resized frame, the unit of the network's output;
4. flip with p = 0.5 (u > 0.5): left' = fliplr(right), right' = fliplr(left),
   proxy_left' = fliplr(proxy_right), proxy_right' = fliplr(proxy_left);
5. colour augmentation with p = 0.5 (u > 0.5), the same values for both images: I^gamma, gamma ~ U(0.8, 1.2);
   * brightness ~ U(0.5, 2.0); * per-channel colour ~ U(0.8, 1.2)^3; clip to [0, 1]. Proxies are untouched;
6. one random crop of the 8-channel stack (RGB left, RGB right, proxy left, proxy right), one location.

Randomness: every draw of a sample has its own generator, seeded from (seed, draw number), so a sample's
augmentation depends only on where it sits in the stream, never on worker scheduling, and a resumed run sees
exactly the samples and augmentations of an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from model.disp_io import read_disparity_png, read_rgb
from model.nearest import resize_nearest
from model.sizes import DEFAULT_NET_SIZE

DatasetName = Literal["kitti", "cityscapes"]
DATASETS: tuple[DatasetName, ...] = ("kitti", "cityscapes")
FLIP_PROBABILITY = 0.5
AUGMENT_PROBABILITY = 0.5
GAMMA_RANGE = (0.8, 1.2)
BRIGHTNESS_RANGE = (0.5, 2.0)
COLOUR_RANGE = (0.8, 1.2)
#: Tag mixed into the seed of the epoch permutations, so that they never share a stream with a sample's draws.
_PERMUTATION_TAG = 0x5EED


class DataError(ValueError):
    """A list line or a file it names that cannot be used. The message names the list file and line."""


@dataclass(frozen=True)
class DataConfig:
    """What the loader produces. Sizes in pixels: the frame is the resized full image, the crop a patch."""

    dataset: DatasetName = "kitti"
    frame_height: int = DEFAULT_NET_SIZE[0]
    frame_width: int = DEFAULT_NET_SIZE[1]
    crop_height: int = 192
    crop_width: int = 640
    augment: bool = True  # flip-with-swap and colour augmentation; False gives plain crops (tests, debugging)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.dataset not in DATASETS:
            raise ValueError(f"dataset must be one of {', '.join(DATASETS)}, got {self.dataset!r}")
        if min(self.frame_height, self.frame_width, self.crop_height, self.crop_width) <= 0:
            raise ValueError("frame and crop sizes must be positive")
        if self.crop_height > self.frame_height or self.crop_width > self.frame_width:
            raise ValueError(
                f"crop {self.crop_height}x{self.crop_width} does not fit in the frame "
                f"{self.frame_height}x{self.frame_width} (HxW)"
            )


@dataclass(frozen=True)
class ListEntry:
    """One line of a list file: the four absolute paths and where they came from (for error messages)."""

    left: Path
    right: Path
    proxy_left: Path
    proxy_right: Path
    where: str  # "list.txt:LINE"


@dataclass(frozen=True)
class AugmentParams:
    """The random choices for one sample. `crop_y`, `crop_x`: top-left corner of the crop in the frame."""

    flip: bool
    colour: bool
    gamma: float
    brightness: float
    colours: tuple[float, float, float]
    crop_y: int
    crop_x: int


@dataclass(frozen=True)
class FrameSample:
    """One sample in the frame: images (H, W, 3) float32 in [0, 1], proxies (H, W) float32 px, 0 = invalid."""

    left: np.ndarray
    right: np.ndarray
    proxy_left: np.ndarray
    proxy_right: np.ndarray


def read_list(list_path: Path, data_root: Path, proxy_root: Path) -> list[ListEntry]:
    """Parse a 4-column list; blank lines are skipped. Raises `DataError` naming the line for a line without
    exactly four columns or naming a file that does not exist."""
    list_path = Path(list_path)
    try:
        lines = list_path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise DataError(f"cannot read the list {list_path}: {exc.strerror or exc}") from exc
    entries = []
    for number, line in enumerate(lines, start=1):
        columns = line.split()
        if not columns:
            continue
        where = f"{list_path}:{number}"
        if len(columns) != 4:
            raise DataError(
                f"{where}: expected 4 columns (left right left_proxy right_proxy), got {len(columns)}"
            )
        entry = ListEntry(
            left=Path(data_root) / columns[0],
            right=Path(data_root) / columns[1],
            proxy_left=Path(proxy_root) / columns[2],
            proxy_right=Path(proxy_root) / columns[3],
            where=where,
        )
        for role, path in (
            ("left image", entry.left),
            ("right image", entry.right),
            ("left proxy", entry.proxy_left),
            ("right proxy", entry.proxy_right),
        ):
            if not path.is_file():
                raise DataError(f"{where}: {role} not found: {path}")
        entries.append(entry)
    if not entries:
        raise DataError(f"{list_path}: the list holds no samples")
    return entries


def cityscapes_rows(height: int) -> int:
    """Rows kept from a Cityscapes image or proxy: the top floor(4H/5) (MRM `(o_height * 4) / 5`)."""
    return (4 * height) // 5


def _read_image(path: Path, where: str, role: str) -> np.ndarray:
    """8-bit RGB (H, W, 3) uint8, read by model/'s one image reader (`model.disp_io.read_rgb`)."""
    try:
        return read_rgb(path)
    except (OSError, ValueError) as exc:
        raise DataError(f"{where}: cannot decode the {role} {path}") from exc


def _read_proxy_px(path: Path, where: str, role: str) -> np.ndarray:
    """A 16-bit proxy PNG as disparity in px of its own resolution, (H, W) float32, 0 = invalid."""
    try:
        return read_disparity_png(path)
    except (OSError, ValueError) as exc:
        raise DataError(f"{where}: cannot use the {role} {path}: {exc}") from exc


def load_frame(entry: ListEntry, config: DataConfig) -> FrameSample:
    """Steps 1-3: decode, (Cityscapes) keep the top 4/5, nearest resize to the frame, proxies to frame px.

    The proxies are divided by 256 at decoding (`model.disp_io`), before the resize; a nearest resize only
    picks values, so this gives the reference's numbers exactly.

    Raises `DataError` naming the list line for an unreadable file or for files of different sizes.
    """
    height, width = config.frame_height, config.frame_width
    left = _read_image(entry.left, entry.where, "left image")
    right = _read_image(entry.right, entry.where, "right image")
    proxy_left = _read_proxy_px(entry.proxy_left, entry.where, "left proxy")
    proxy_right = _read_proxy_px(entry.proxy_right, entry.where, "right proxy")
    shapes = {a.shape[:2] for a in (left, right, proxy_left, proxy_right)}
    if len(shapes) != 1:
        raise DataError(
            f"{entry.where}: images and proxies must have one size, got "
            f"{left.shape[:2]}, {right.shape[:2]}, {proxy_left.shape}, {proxy_right.shape} (H, W)"
        )
    if config.dataset == "cityscapes":
        keep = cityscapes_rows(left.shape[0])
        left, right, proxy_left, proxy_right = (a[:keep] for a in (left, right, proxy_left, proxy_right))
    original_width = proxy_left.shape[1]
    to_frame_px = np.float32(width) / np.float32(original_width)

    def image_to_frame(image: np.ndarray) -> np.ndarray:
        # tf.image.convert_image_dtype: uint8 -> float32 as x * (1 / 255), in float32
        return resize_nearest(image, (height, width)).astype(np.float32) * np.float32(1.0 / 255.0)

    def proxy_to_frame(disp_px: np.ndarray) -> np.ndarray:
        return resize_nearest(disp_px, (height, width)) * to_frame_px

    return FrameSample(
        left=image_to_frame(left),
        right=image_to_frame(right),
        proxy_left=proxy_to_frame(proxy_left),
        proxy_right=proxy_to_frame(proxy_right),
    )


def draw_augment_params(rng: np.random.Generator, config: DataConfig) -> AugmentParams:
    """Draw the random choices of one sample, always in the same order (flip, augment, gamma, brightness,
    colours, crop y, crop x). With `config.augment` False the flip and colour choices are off."""
    flip = bool(rng.uniform(0.0, 1.0) > FLIP_PROBABILITY)
    colour = bool(rng.uniform(0.0, 1.0) > AUGMENT_PROBABILITY)
    gamma = float(rng.uniform(*GAMMA_RANGE))
    brightness = float(rng.uniform(*BRIGHTNESS_RANGE))
    c0, c1, c2 = (float(c) for c in rng.uniform(*COLOUR_RANGE, size=3))
    crop_y = int(rng.integers(0, config.frame_height - config.crop_height + 1))
    crop_x = int(rng.integers(0, config.frame_width - config.crop_width + 1))
    return AugmentParams(
        flip=flip and config.augment,
        colour=colour and config.augment,
        gamma=gamma,
        brightness=brightness,
        colours=(c0, c1, c2),
        crop_y=crop_y,
        crop_x=crop_x,
    )


def flip_swap(sample: FrameSample) -> FrameSample:
    """Step 4: mirror the scene: the flipped right view becomes the left one and vice versa."""
    return FrameSample(
        left=sample.right[:, ::-1],
        right=sample.left[:, ::-1],
        proxy_left=sample.proxy_right[:, ::-1],
        proxy_right=sample.proxy_left[:, ::-1],
    )


def colour_augment(image: np.ndarray, params: AugmentParams) -> np.ndarray:
    """Step 5 on one (H, W, 3) image in [0, 1]: gamma, brightness, per-channel colour, clip (MD order)."""
    colours = np.asarray(params.colours, dtype=np.float32)
    out = np.power(image, np.float32(params.gamma)) * np.float32(params.brightness) * colours
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def augment_and_crop(sample: FrameSample, params: AugmentParams, config: DataConfig) -> FrameSample:
    """Steps 4-6: flip-with-swap, colour augmentation (both images alike), one crop of all four maps."""
    if params.flip:
        sample = flip_swap(sample)
    left, right = sample.left, sample.right
    if params.colour:
        left, right = colour_augment(left, params), colour_augment(right, params)
    rows = slice(params.crop_y, params.crop_y + config.crop_height)
    cols = slice(params.crop_x, params.crop_x + config.crop_width)
    return FrameSample(
        left=np.ascontiguousarray(left[rows, cols]),
        right=np.ascontiguousarray(right[rows, cols]),
        proxy_left=np.ascontiguousarray(sample.proxy_left[rows, cols]),
        proxy_right=np.ascontiguousarray(sample.proxy_right[rows, cols]),
    )


def sample_generator(seed: int, draw: int) -> np.random.Generator:
    """The generator of the `draw`-th sample of the stream (0-based over the whole run)."""
    return np.random.default_rng([seed, draw])


class StereoProxyDataset(Dataset[dict[str, Tensor]]):
    """Map-style dataset indexed by `(list_index, draw)` keys (from `ShardedStreamSampler`).

    An item is a dict of CHW float32 tensors: `left`, `right` (3, h, w) in [0, 1] and `proxy_left`,
    `proxy_right` (1, h, w) in pixels of the frame, 0 = invalid; h x w is the crop.
    """

    def __init__(self, list_path: Path, data_root: Path, proxy_root: Path, config: DataConfig) -> None:
        self.config = config
        self.entries = read_list(list_path, data_root, proxy_root)

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, Tensor]:
        index, draw = key
        frame = load_frame(self.entries[index], self.config)
        params = draw_augment_params(sample_generator(self.config.seed, draw), self.config)
        crop = augment_and_crop(frame, params, self.config)
        return {
            "left": torch.from_numpy(crop.left).permute(2, 0, 1).contiguous(),  # (3, h, w)
            "right": torch.from_numpy(crop.right).permute(2, 0, 1).contiguous(),
            "proxy_left": torch.from_numpy(crop.proxy_left)[None],  # (1, h, w)
            "proxy_right": torch.from_numpy(crop.proxy_right)[None],
        }


class ShardedStreamSampler(Sampler[tuple[int, int]]):
    """An endless stream of `(list_index, draw)` keys, a fresh full random permutation of the list per epoch,
    sharded by rank: step s of the run uses the global draws s*B .. s*B + B - 1 (B = global batch), and rank r
    of W takes the contiguous slice r*B/W .. (r+1)*B/W - 1 of them. The stream of a step depends only on
    (seed, step), not on the number of ranks, and `start_step` resumes it exactly.

    This is a deliberate deviation from the reference, which reads the list in order
    (`string_input_producer(shuffle=False)`) and only shuffles within a 32 + B `shuffle_batch` queue; a
    per-epoch full shuffle is the usual choice and does not depend on how the list was ordered.
    """

    def __init__(
        self,
        num_samples: int,
        global_batch_size: int,
        seed: int,
        *,
        rank: int = 0,
        world_size: int = 1,
        start_step: int = 0,
    ) -> None:
        if num_samples <= 0:
            raise ValueError("num_samples must be positive")
        if global_batch_size % world_size:
            raise ValueError(
                f"the batch size {global_batch_size} is not divisible by the {world_size} processes"
            )
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world size {world_size}")
        self.num_samples = num_samples
        self.global_batch_size = global_batch_size
        self.local_batch_size = global_batch_size // world_size
        self.seed = seed
        self.rank = rank
        self.start_step = start_step
        self._epoch_cache: tuple[int, np.ndarray] | None = None

    def permutation(self, epoch: int) -> np.ndarray:
        """The list order of `epoch` (num_samples,) int64."""
        if self._epoch_cache is None or self._epoch_cache[0] != epoch:
            order = np.random.default_rng([self.seed, _PERMUTATION_TAG, epoch]).permutation(self.num_samples)
            self._epoch_cache = (epoch, order)
        return self._epoch_cache[1]

    def keys_for_step(self, step: int) -> list[tuple[int, int]]:
        """This rank's `(list_index, draw)` keys of step `step` (0-based), in batch order."""
        first = step * self.global_batch_size + self.rank * self.local_batch_size
        keys = []
        for draw in range(first, first + self.local_batch_size):
            epoch, position = divmod(draw, self.num_samples)
            keys.append((int(self.permutation(epoch)[position]), draw))
        return keys

    def __iter__(self) -> Iterator[tuple[int, int]]:
        step = self.start_step
        while True:
            yield from self.keys_for_step(step)
            step += 1
