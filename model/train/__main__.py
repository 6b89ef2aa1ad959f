"""`python -m model.train` and `torchrun -m model.train`: the `mrm-train` command (see `model.train.cli`)."""

from __future__ import annotations

import sys

from model.train.cli import main

if __name__ == "__main__":
    sys.exit(main())
