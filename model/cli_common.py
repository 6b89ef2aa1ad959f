"""Shared command-line plumbing for every `mrm-*` console script (torch-free).

Conventions: `--help` on every command; bad arguments exit with status 2 and a one-line reason on stderr;
long work shows a tqdm progress bar on stderr.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import NoReturn


class CliError(Exception):
    """A user-facing failure: printed as one line, exit status `exit_code`."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def first_line(exc: BaseException) -> str:
    """The first line of `exc`'s message, surrounding whitespace removed ("" for an empty message): what a
    one-line error keeps of a library's multi-line exception."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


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
