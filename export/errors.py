"""The export's error type, torch-free so that the frame reader (`export.frames`) and the benchmarks can raise
and catch it without importing the exporter."""

from __future__ import annotations


class ExportError(RuntimeError):
    """The export cannot be done or did not verify (one-line reason)."""
