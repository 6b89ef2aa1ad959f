"""Command-line plumbing of the service's console scripts (`mrm-serve`, `mrm-predict`).

Conventions: `--help` on every command; bad arguments exit with status 2 and a one-line reason on stderr. Why
the service has its own copy of these few lines: it imports nothing from `model` or `export`, so that its image
installs neither torch nor the exporter.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import NoReturn


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse that reports bad arguments as a single line (`prog: error: reason`) instead of usage + error."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        sys.exit(2)


def fail(prog: str, message: str, exit_code: int = 1) -> NoReturn:
    """Print a one-line reason to stderr and exit."""
    sys.stderr.write(f"{prog}: error: {message}\n")
    sys.exit(exit_code)


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr with a compact format; `verbose` turns on DEBUG."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
