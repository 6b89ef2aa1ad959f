"""Accuracy and speed of the proxy-label matchers on the sample pairs in ``tests/data`` (torch-free).

For each pair (KITTI 2015 ``000046_10`` with ``disp_occ_0`` GT, Middlebury 2003 Cones quarter size with
``disp_left.tif`` GT at 64 disparities, SceneFlow FlyingThings3D ``A-0032-0006`` with PFM GT) and each
matcher it reports, on the pixels with ground truth:

- ``<3px``: % of the pixels that have a proxy whose error is below 3 px (the paper's 96.1 % figure);
- ``density``: % of the GT pixels that have a proxy (after the LR check);
- ``EPE``: mean absolute error (px) on those pixels;
- ``time``: median wall time per pair over ``repeats`` runs (the matcher with its right-view map, LR
  check and speckle filter), and the median CPU time of the process. Every matcher runs once before
  timing, so numba's JIT compilation / cache loading is excluded. Runs of the matchers are interleaved
  so that a change in machine load hits all of them alike.

Matchers: ``sgm`` (ours), ``sgbm`` (OpenCV StereoSGBM MODE_HH through the same pipeline: padding, right
map, LR check, speckles) and ``opencv-sgbm-left`` — a single plain ``StereoSGBM.compute`` for the left
view only (the usual OpenCV baseline, with no right map and no LR check), which the speed target refers to.

Run ``python -m benchmarks.sgm`` to print the table.
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.cli_common import OneLineArgumentParser
from model.disp_io import read_disparity_png, read_pfm, read_stereo_image
from model.proxy.sgm import SGMConfig, compute_disparity_pair, make_sgbm_matcher

#: The sample set this repository carries (``tests/data``, see its README).
DEFAULT_DATA_ROOT = Path(__file__).resolve().parents[1] / "tests" / "data"
MATCHER_NAMES = ("sgm", "sgbm", "opencv-sgbm-left")
BASELINE = "opencv-sgbm-left"


@dataclass(frozen=True)
class BenchPair:
    """A sample pair with ground truth: images (RGB or gray), GT disparity in px (0 / non-finite = none)."""

    name: str
    left: np.ndarray
    right: np.ndarray
    gt_disp_px: np.ndarray
    max_disp: int


@dataclass(frozen=True)
class BenchRow:
    """One (pair, matcher) result; percentages in 0..100, times in seconds."""

    pair: str
    size: str
    max_disp: int
    matcher: str
    acc3_pct: float
    density_pct: float
    epe_px: float
    median_wall_s: float
    median_cpu_s: float
    runs: int


def load_pairs(data_root: Path = DEFAULT_DATA_ROOT) -> list[BenchPair]:
    """The three sample pairs of ``data_root`` (see ``tests/data/README.md``)."""
    from PIL import Image

    kitti = data_root / "kitti2015_stereo_sample" / "training"
    cones = data_root / "middlebury2003_cones_Q"
    flying = data_root / "sceneflow_flyingthings3d_sample"
    with Image.open(cones / "disp_left.tif") as tif:
        cones_gt = np.array(tif, dtype=np.float32)
    return [
        BenchPair(
            "KITTI 2015 000046_10",
            read_stereo_image(kitti / "image_2" / "000046_10.png"),
            read_stereo_image(kitti / "image_3" / "000046_10.png"),
            read_disparity_png(kitti / "disp_occ_0" / "000046_10.png"),
            192,
        ),
        BenchPair(
            "Middlebury03 Cones Q",
            read_stereo_image(cones / "left.png"),
            read_stereo_image(cones / "right.png"),
            cones_gt,
            64,
        ),
        BenchPair(
            "SceneFlow A-0032-0006",
            read_stereo_image(flying / "RGB_cleanpass" / "left" / "A-0032-0006.png"),
            read_stereo_image(flying / "RGB_cleanpass" / "right" / "A-0032-0006.png"),
            read_pfm(flying / "disparity" / "left" / "A-0032-0006.pfm"),
            192,
        ),
    ]


def score(disp_px: np.ndarray, gt_disp_px: np.ndarray) -> tuple[float, float, float]:
    """``(acc3_pct, density_pct, epe_px)`` of a map (0 = no estimate) against GT (≤ 0 / non-finite = none).

    ``acc3_pct``: % of GT pixels with an estimate whose error is < 3 px; ``density_pct``: % of GT pixels
    with an estimate; ``epe_px``: their mean absolute error. NaN where nothing is comparable.
    """
    gt = np.asarray(gt_disp_px, dtype=np.float64)
    has_gt = np.isfinite(gt) & (gt > 0)
    both = has_gt & (np.asarray(disp_px) > 0)
    n_gt, n_both = int(has_gt.sum()), int(both.sum())
    if n_both == 0:
        return float("nan"), 0.0 if n_gt else float("nan"), float("nan")
    err = np.abs(np.asarray(disp_px, dtype=np.float64)[both] - gt[both])
    return float(100.0 * (err < 3.0).mean()), float(100.0 * n_both / n_gt), float(err.mean())


def _matchers(pair: BenchPair) -> dict[str, Callable[[], np.ndarray]]:
    sgm_cfg = SGMConfig(matcher="sgm", max_disp=pair.max_disp)
    sgbm_cfg = SGMConfig(matcher="sgbm", max_disp=pair.max_disp)
    plain = make_sgbm_matcher(sgbm_cfg, 1 if pair.left.ndim == 2 else pair.left.shape[2])

    def opencv_left() -> np.ndarray:
        raw = plain.compute(pair.left, pair.right)
        return np.where(raw > 0, raw / np.float32(16.0), np.float32(0.0))

    return {
        "sgm": lambda: compute_disparity_pair(pair.left, pair.right, sgm_cfg)[0],
        "sgbm": lambda: compute_disparity_pair(pair.left, pair.right, sgbm_cfg)[0],
        BASELINE: opencv_left,
    }


def run_benchmark(
    data_root: Path = DEFAULT_DATA_ROOT,
    repeats: int = 5,
    matchers: Sequence[str] = MATCHER_NAMES,
    progress: Callable[[str], object] | None = None,
) -> list[BenchRow]:
    """Score and time ``matchers`` on every sample pair; one row per (pair, matcher), pairs in order.

    ``repeats`` timed runs per matcher and pair (after one untimed warm-up run, which also gives the
    scored map); ``progress`` receives a short line before each pair.
    """
    unknown = sorted(set(matchers) - set(MATCHER_NAMES))
    if unknown:
        raise ValueError(f"unknown matchers {unknown}; choose from {MATCHER_NAMES}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    rows: list[BenchRow] = []
    for pair in load_pairs(data_root):
        if progress is not None:
            progress(f"{pair.name}: {pair.left.shape[1]}x{pair.left.shape[0]}, {pair.max_disp} disparities")
        runners = {name: fn for name, fn in _matchers(pair).items() if name in matchers}
        maps = {name: fn() for name, fn in runners.items()}  # warm-up: JIT compile / cache load excluded
        wall: dict[str, list[float]] = {name: [] for name in runners}
        cpu: dict[str, list[float]] = {name: [] for name in runners}
        for _ in range(repeats):
            for name, fn in runners.items():
                t_wall, t_cpu = time.perf_counter(), time.process_time()
                fn()
                wall[name].append(time.perf_counter() - t_wall)
                cpu[name].append(time.process_time() - t_cpu)
        for name in runners:
            acc3, density, epe = score(maps[name], pair.gt_disp_px)
            rows.append(
                BenchRow(
                    pair=pair.name,
                    size=f"{pair.left.shape[1]}x{pair.left.shape[0]}",
                    max_disp=pair.max_disp,
                    matcher=name,
                    acc3_pct=acc3,
                    density_pct=density,
                    epe_px=epe,
                    median_wall_s=statistics.median(wall[name]),
                    median_cpu_s=statistics.median(cpu[name]),
                    runs=repeats,
                )
            )
    return rows


def format_table(rows: Sequence[BenchRow]) -> str:
    """Markdown table of ``rows``; ``×base`` is the wall time over ``opencv-sgbm-left`` on the same pair."""
    base = {r.pair: r.median_wall_s for r in rows if r.matcher == BASELINE}
    lines = [
        "| pair | size | ndisp | matcher | <3px of valid (%) | density on GT (%) | EPE (px) "
        "| time/pair (s) | CPU/pair (s) | ×base |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = f"{r.median_wall_s / base[r.pair]:.2f}" if r.pair in base else "–"
        lines.append(
            f"| {r.pair} | {r.size} | {r.max_disp} | {r.matcher} | {r.acc3_pct:.2f} | {r.density_pct:.1f} "
            f"| {r.epe_px:.2f} | {r.median_wall_s:.3f} | {r.median_cpu_s:.3f} | {ratio} |"
        )
    runs = rows[0].runs if rows else 0
    lines.append("")
    lines.append(
        f"time/pair: median wall time of {runs} interleaved runs after one warm-up run per matcher (numba JIT "
        "compilation excluded; it is cached on disk). sgm and sgbm include the right-view map, the LR check "
        "(eps = 1 px) and the speckle filter; opencv-sgbm-left is one plain StereoSGBM.compute (MODE_HH, "
        "left view only). ×base = time / opencv-sgbm-left time on the same pair. "
        "CPU/pair: process CPU time (all threads)."
    )
    c = SGMConfig()
    lines.append(
        f"sgm: 9x7 census, 8 paths, P1={c.p1}, P2={c.p2} (constant), WTA + parabola, LR check, speckles "
        f"<= {c.speckle_max_size} px (step {c.speckle_max_diff_px:g} px) removed, {c.threads} threads; "
        f"sgbm: block {c.sgbm_block_size}, P1/P2 = 8/32*C*b^2, uniqueness {c.sgbm_uniqueness_ratio}, "
        f"internal speckles {c.sgbm_speckle_window}/{c.sgbm_speckle_range}."
    )
    return "\n".join(lines)


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog="python -m benchmarks.sgm",
        description="Accuracy and speed of the SGM proxy-label matchers on the sample stereo pairs.",
    )
    parser.add_argument(
        "--data-root",
        type=Path,
        default=DEFAULT_DATA_ROOT,
        help="the sample-data folder (default: the repository's tests/data)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per matcher and pair (default 5)")
    parser.add_argument(
        "--matchers", nargs="+", choices=MATCHER_NAMES, default=list(MATCHER_NAMES), help="matchers to run"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Print the benchmark table (markdown) to stdout; progress lines go to stderr."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if not args.data_root.is_dir():
        parser.error(f"--data-root {str(args.data_root)!r} is not a folder")
    rows = run_benchmark(
        args.data_root, args.repeats, args.matchers, progress=lambda m: sys.stderr.write(m + "\n")
    )
    sys.stdout.write(format_table(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
