"""monoResMatch in PyTorch (Tosi, Aleotti, Poggi, Mattoccia, CVPR 2019).

The torch-backed public API (`build_model`, `ModelConfig`, `load_checkpoint`, ...) is loaded lazily, so that
torch-free submodules such as `model.proxy.sgm` and `model.cli_common` can be imported without torch installed.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "ModelConfig",
    "MonoResMatch",
    "NetworkOutput",
    "build_model",
    "load_checkpoint",
    "save_checkpoint",
]

_LAZY = {
    "ModelConfig": "model.network",
    "MonoResMatch": "model.network",
    "NetworkOutput": "model.network",
    "build_model": "model.network",
    "load_checkpoint": "model.checkpoint",
    "save_checkpoint": "model.checkpoint",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'model' has no attribute {name!r}")
