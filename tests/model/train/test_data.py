"""Training data (docs/network.md#proxy-labels, #training-recipe) on the real KITTI 2015 pair, against
hand-computed indices and PIL decoding.

The GT disparity `disp_occ_0` is a real 16-bit PNG in the proxy format, so it serves as the left proxy.
"""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from model.train.data import (
    AugmentParams,
    DataConfig,
    DataError,
    ListEntry,
    ShardedStreamSampler,
    StereoProxyDataset,
    augment_and_crop,
    cityscapes_rows,
    colour_augment,
    draw_augment_params,
    load_frame,
    read_list,
    sample_generator,
)
from tests.conftest import DATA

KITTI = DATA / "kitti2015_stereo_sample" / "training"
LEFT, RIGHT, GT = "image_2/000046_10.png", "image_3/000046_10.png", "disp_occ_0/000046_10.png"
H0, W0 = 375, 1242  # the pair's size


def pil(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path))


@pytest.fixture(scope="module")
def originals() -> dict[str, np.ndarray]:
    return {"left": pil(KITTI / LEFT), "right": pil(KITTI / RIGHT), "gt": pil(KITTI / GT)}


def kitti_entry(proxy_right: str = GT) -> ListEntry:
    return ListEntry(KITTI / LEFT, KITTI / RIGHT, KITTI / GT, KITTI / proxy_right, where="list.txt:1")


def no_augment(crop_y: int = 0, crop_x: int = 0, **changes: object) -> AugmentParams:
    base = {"flip": False, "colour": False, "gamma": 1.0, "brightness": 1.0, "colours": (1.0, 1.0, 1.0)}
    base.update(changes)
    return AugmentParams(crop_y=crop_y, crop_x=crop_x, **base)  # type: ignore[arg-type]


def test_kitti_frame_is_nearest_resize_and_proxy_in_frame_pixels(originals: dict[str, np.ndarray]) -> None:
    frame = load_frame(kitti_entry(), DataConfig(dataset="kitti", frame_height=384, frame_width=1280))
    assert frame.left.shape == (384, 1280, 3) and frame.proxy_left.shape == (384, 1280)
    assert frame.left.dtype == np.float32 and frame.proxy_left.dtype == np.float32
    for y, x, y0, x0 in ((0, 0, 0, 0), (200, 100, 195, 97), (383, 1279, 374, 1241), (50, 1000, 48, 970)):
        np.testing.assert_array_equal(frame.left[y, x], originals["left"][y0, x0] * np.float32(1 / 255))
        np.testing.assert_array_equal(frame.right[y, x], originals["right"][y0, x0] * np.float32(1 / 255))
        expected_px = originals["gt"][y0, x0] / 256.0 * 1280 / 1242  # px of the 1280-wide frame
        np.testing.assert_allclose(frame.proxy_left[y, x], expected_px, rtol=1e-6)
    # the whole frame against torch's nearest resize (= TF1's, docs/network.md#legacy-resizes)
    ref = F.interpolate(torch.from_numpy(originals["gt"].astype(np.float32))[None, None], (384, 1280))[0, 0]
    np.testing.assert_allclose(frame.proxy_left, ref.numpy() / 256 * 1280 / 1242, rtol=1e-6)
    valid = originals["gt"] > 0
    assert (frame.proxy_left > 0).mean() == pytest.approx(valid.mean(), abs=0.005)  # 0 stays invalid
    assert frame.proxy_left.max() == pytest.approx(originals["gt"].max() / 256 * 1280 / 1242, rel=1e-6)


def test_crop_is_one_window_of_all_four_maps() -> None:
    config = DataConfig(frame_height=192, frame_width=640, crop_height=64, crop_width=128)
    frame = load_frame(kitti_entry(), config)
    crop = augment_and_crop(frame, no_augment(crop_y=70, crop_x=300), config)
    assert crop.left.shape == (64, 128, 3) and crop.proxy_right.shape == (64, 128)
    np.testing.assert_array_equal(crop.left, frame.left[70:134, 300:428])
    np.testing.assert_array_equal(crop.right, frame.right[70:134, 300:428])
    np.testing.assert_array_equal(crop.proxy_left, frame.proxy_left[70:134, 300:428])
    np.testing.assert_array_equal(crop.proxy_right, frame.proxy_right[70:134, 300:428])


def test_flip_swaps_views_and_proxies(tmp_path: Path) -> None:
    # a distinct right proxy: the GT with every value halved
    gt = pil(KITTI / GT)
    Image.fromarray((gt // 2).astype(np.uint16)).save(tmp_path / "half.png")
    config = DataConfig(frame_height=192, frame_width=640, crop_height=64, crop_width=128)
    frame = load_frame(kitti_entry(proxy_right=str(tmp_path / "half.png")), config)
    crop = augment_and_crop(frame, no_augment(crop_y=10, crop_x=500, flip=True), config)
    w = 640
    cols = w - 1 - np.arange(500, 628)  # column j of the crop comes from frame column W - 1 - (x0 + j)
    np.testing.assert_array_equal(crop.left, frame.right[10:74][:, cols])
    np.testing.assert_array_equal(crop.right, frame.left[10:74][:, cols])
    np.testing.assert_array_equal(crop.proxy_left, frame.proxy_right[10:74][:, cols])
    np.testing.assert_array_equal(crop.proxy_right, frame.proxy_left[10:74][:, cols])
    assert not np.array_equal(frame.proxy_left, frame.proxy_right)


def test_colour_augmentation_order_and_clip() -> None:
    config = DataConfig(frame_height=192, frame_width=640, crop_height=64, crop_width=128)
    frame = load_frame(kitti_entry(), config)
    params = no_augment(crop_y=0, crop_x=0, colour=True, gamma=1.1, brightness=1.9, colours=(0.85, 1.0, 1.15))
    crop = augment_and_crop(frame, params, config)
    for name in ("left", "right"):
        src = getattr(frame, name)[:64, :128].astype(np.float64)
        expected = np.clip(
            src**1.1 * 1.9 * np.array([0.85, 1.0, 1.15]), 0, 1
        )  # gamma, brightness, colour, clip
        np.testing.assert_allclose(getattr(crop, name), expected, atol=2e-6)
    assert crop.left.max() == 1.0  # brightness 1.9 saturates the bright sky
    np.testing.assert_array_equal(crop.proxy_left, frame.proxy_left[:64, :128])  # proxies untouched
    # pure gamma on a known value: 0.25 ** 2 = 0.0625
    single = colour_augment(np.full((1, 1, 3), 0.25, np.float32), no_augment(gamma=2.0))
    np.testing.assert_allclose(single, 0.0625, rtol=1e-6)


def test_cityscapes_keeps_top_four_fifths(tmp_path: Path, originals: dict[str, np.ndarray]) -> None:
    assert cityscapes_rows(1024) == 819 and cityscapes_rows(H0) == 300
    # paint the bottom fifth of both images pure red and of the proxies with 200 px: Cityscapes mode drops it
    for name, src in (("left", originals["left"]), ("right", originals["right"])):
        painted = src.copy()
        painted[300:] = (255, 0, 0)
        Image.fromarray(painted).save(tmp_path / f"{name}.png")
    gt = originals["gt"].copy()
    gt[300:] = 200 * 256
    Image.fromarray(gt).save(tmp_path / "gt.png")
    gt_path = tmp_path / "gt.png"
    entry = ListEntry(tmp_path / "left.png", tmp_path / "right.png", gt_path, gt_path, where="l:1")
    frame = load_frame(
        entry, DataConfig(dataset="cityscapes", frame_height=512, frame_width=1024, crop_width=512)
    )
    red = np.all(frame.left == np.array([1.0, 0.0, 0.0], np.float32), axis=-1)
    assert not red.any() and frame.proxy_left.max() < 200 * 1024 / 1242
    # frame row 511 reads row floor(511 * 300 / 512) = 299, the last kept one; column 1000 -> floor(1212.9)
    np.testing.assert_array_equal(frame.left[511, 1000], originals["left"][299, 1212] * np.float32(1 / 255))
    np.testing.assert_allclose(
        frame.proxy_left[511, 1000], originals["gt"][299, 1212] / 256 * 1024 / 1242, 1e-6
    )
    kitti_frame = load_frame(
        entry, DataConfig(dataset="kitti", frame_height=512, frame_width=1024, crop_width=512)
    )
    assert np.all(kitti_frame.left == np.array([1.0, 0.0, 0.0], np.float32), axis=-1).any()


def write_list(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "list.txt"
    path.write_text("".join(f"{line}\n" for line in lines))
    return path


def test_missing_file_names_file_and_line(tmp_path: Path) -> None:
    good = f"{LEFT} {RIGHT} {GT} {GT}"
    bad = f"{LEFT} image_3/nope.png {GT} {GT}"
    path = write_list(tmp_path, [good, "", bad])
    with pytest.raises(DataError, match=r"list\.txt:3: right image not found: .*image_3/nope\.png"):
        read_list(path, KITTI, KITTI)
    with pytest.raises(DataError, match=r"list\.txt:1: expected 4 columns .* got 3"):
        read_list(write_list(tmp_path, [f"{LEFT} {RIGHT} {GT}"]), KITTI, KITTI)
    entries = read_list(write_list(tmp_path, [good, "", good]), KITTI, KITTI)
    assert [e.where for e in entries] == [f"{path}:1", f"{path}:3"]
    assert entries[0].proxy_left == KITTI / GT


def test_unreadable_file_names_file_and_line(tmp_path: Path) -> None:
    (tmp_path / "broken.png").write_bytes(b"not a png at all")
    shutil.copy(KITTI / LEFT, tmp_path / "left8.png")
    gt = KITTI / GT  # an absolute column ignores the root
    path = write_list(tmp_path, [f"{LEFT} {RIGHT} {gt} {gt}", f"{LEFT} {RIGHT} broken.png {gt}"])
    dataset = StereoProxyDataset(path, KITTI, tmp_path, DataConfig())
    with pytest.raises(DataError, match=r"list\.txt:2: cannot use the left proxy .*broken\.png"):
        dataset[(1, 0)]
    # an 8-bit image where a 16-bit proxy belongs is refused, not silently read as disparity / 256
    path = write_list(tmp_path, [f"{LEFT} {RIGHT} left8.png {gt}"])
    with pytest.raises(DataError, match=r"list\.txt:1: cannot use the left proxy .*left8\.png: .*16-bit"):
        StereoProxyDataset(path, KITTI, tmp_path, DataConfig())[(0, 0)]


def test_dataset_items_are_seeded_per_draw(tmp_path: Path) -> None:
    config = DataConfig(frame_height=192, frame_width=640, crop_height=64, crop_width=128, seed=3)
    dataset = StereoProxyDataset(write_list(tmp_path, [f"{LEFT} {RIGHT} {GT} {GT}"]), KITTI, KITTI, config)
    a, again, other = dataset[(0, 5)], dataset[(0, 5)], dataset[(0, 6)]
    assert a["left"].shape == (3, 64, 128) and a["proxy_left"].shape == (1, 64, 128)
    for key in a:
        torch.testing.assert_close(a[key], again[key], rtol=0, atol=0)
    assert not torch.equal(a["left"], other["left"])
    # the draws follow the stated probabilities and the crop stays inside the frame
    params = [draw_augment_params(sample_generator(3, d), config) for d in range(2000)]
    assert 0.45 < np.mean([p.flip for p in params]) < 0.55
    assert 0.45 < np.mean([p.colour for p in params]) < 0.55
    assert {p.crop_y for p in params} == set(range(192 - 64 + 1))
    assert all(0 <= p.crop_x <= 640 - 128 for p in params) and max(p.crop_x for p in params) > 500
    assert all(0.8 <= p.gamma <= 1.2 and 0.5 <= p.brightness <= 2.0 for p in params)
    assert all(0.8 <= c <= 1.2 for p in params for c in p.colours)
    off = DataConfig(frame_height=192, frame_width=640, crop_height=64, crop_width=128, augment=False)
    assert not any(draw_augment_params(sample_generator(3, d), off).flip for d in range(50))


def test_sampler_full_shuffle_per_epoch_sharding_and_resume() -> None:
    n, batch = 7, 6
    single = ShardedStreamSampler(n, batch, seed=11)
    steps = [single.keys_for_step(s) for s in range(7)]  # 42 draws = 6 epochs
    draws = [key for step in steps for key in step]
    assert [d for _, d in draws] == list(range(42))
    epochs = [sorted(i for i, d in draws if d // n == e) for e in range(6)]
    assert all(epoch == list(range(n)) for epoch in epochs)  # each sample exactly once per epoch
    assert len({tuple(i for i, d in draws if d // n == e) for e in range(6)}) > 1  # a new order per epoch
    for world in (2, 3):
        shards = [ShardedStreamSampler(n, batch, seed=11, rank=r, world_size=world) for r in range(world)]
        for s in range(7):
            assert [k for shard in shards for k in shard.keys_for_step(s)] == steps[s]
    resumed = iter(ShardedStreamSampler(n, batch, seed=11, start_step=4))
    assert [next(resumed) for _ in range(2 * batch)] == steps[4] + steps[5]
    counts = Counter(i for i, _ in draws)
    assert set(counts.values()) == {6}
    with pytest.raises(ValueError, match="not divisible"):
        ShardedStreamSampler(n, batch, seed=0, world_size=4)
