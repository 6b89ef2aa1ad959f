"""The depth service: FastAPI + onnxruntime on CPU. Imports no torch.

`DepthModel` and `DepthResult` (`service.api`, the Python API) load lazily, so `import service.contract` stays
light (no onnxruntime, no numpy).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from service.api import DepthModel, DepthResult

__all__ = ["DepthModel", "DepthResult"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from service import api

        return getattr(api, name)
    raise AttributeError(f"module 'service' has no attribute {name!r}")
