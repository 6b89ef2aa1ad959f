"""Write an UNTRAINED checkpoint with the golden test's recipe weights (He-normal, disparity heads biased to 4 px).

A reproducible network whose disparities are several pixels (the default init gives ~0.01 px), for benchmarks and
reduced-precision checks until trained weights exist (`mrm-bench` in the README). Needs ../shared/reference.

    python scripts/recipe_checkpoint.py OUT.pt
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if len(argv) != 1 or argv[0].startswith("-"):
        logging.error("usage: python scripts/recipe_checkpoint.py OUT.pt")
        return 2
    sys.path.insert(0, str(REPO))
    from tests.model.test_golden import write_recipe_checkpoint

    write_recipe_checkpoint(Path(argv[0]))
    logging.info("wrote %s (UNTRAINED: golden recipe weights)", argv[0])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
