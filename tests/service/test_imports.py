"""The service imports neither torch nor TensorFlow nor the project's torch side (`model`, `export`): checked in a
fresh interpreter, over every module of the package."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

FORBIDDEN = ("model", "export", "torch", "torchvision", "tensorflow", "onnx")
PROBE = f"""
import importlib, pkgutil, sys
import service, service.http.app
service.http.app.create_app()
for module in pkgutil.iter_modules(service.__path__):
    importlib.import_module(f"service.{{module.name}}")
heavy = sorted(m for m in sys.modules if m.split(".")[0] in {FORBIDDEN!r})
print(len([name for name in sys.modules if name.startswith("service.")]), heavy)
"""


def test_importing_every_service_module_pulls_in_no_model_export_torch_or_tensorflow() -> None:
    done = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=REPO, timeout=120
    )
    assert done.returncode == 0, done.stderr
    count, heavy = done.stdout.strip().split(" ", 1)
    assert int(count) >= 17  # every service module was imported
    assert heavy == "[]"  # nothing of the forbidden packages (the onnx package included)
