"""The service never imports torch: checked in a fresh interpreter, over every module of the package."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

PROBE = """
import importlib, pkgutil, sys
import service, service.app, service.cli, service.predict, service.healthcheck
app = service.app.create_app()
for module in pkgutil.iter_modules(service.__path__):
    importlib.import_module(f"service.{module.name}")
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "torchvision", "onnx", "export"))
print(len([name for name in sys.modules if name.startswith("service.")]), heavy)
"""


def test_importing_the_service_never_imports_torch() -> None:
    done = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=REPO, timeout=120
    )
    assert done.returncode == 0, done.stderr
    count, heavy = done.stdout.strip().split(" ", 1)
    assert int(count) >= 15  # every service module was imported
    assert heavy == "[]"  # neither torch, nor the onnx package, nor the torch-based exporter
