"""requirements/serve.lock, which the Dockerfile installs with `--require-hashes --no-deps`, is in sync with
pyproject.toml: every requirement the image needs is pinned there, to a version its specifier allows, with hashes.
(Refresh it with scripts/lock.sh.)"""

from __future__ import annotations

import re

import tomllib
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tests.conftest import REPO

LOCK = REPO / "requirements" / "serve.lock"
#: The image's platform (python:3.11-slim on linux x86_64): the markers the lock was resolved for.
IMAGE_ENVIRONMENT = {"sys_platform": "linux", "platform_machine": "x86_64", "python_version": "3.11"}
PIN = re.compile(r"^(?P<name>[A-Za-z0-9._-]+)==(?P<version>[^\s;\\]+)")


def _lock_entries() -> dict[str, tuple[str, list[str]]]:
    """Canonical name -> (pinned version, sha256 hashes) of every entry of the lock."""
    text = re.sub(r"\\\n", " ", LOCK.read_text())
    entries: dict[str, tuple[str, list[str]]] = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        match = PIN.match(line)
        assert match, f"not an exact pin (name==version): {line[:80]}"
        hashes = re.findall(r"--hash=sha256:([0-9a-f]{64})\b", line)
        entries[canonicalize_name(match["name"])] = (match["version"], hashes)
    return entries


def _image_requirements() -> list[Requirement]:
    """The base dependencies, the `serve` extra and the build requirements, as they apply in the image."""
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    project = pyproject["project"]
    names = [
        *project["dependencies"],
        *project["optional-dependencies"]["serve"],
        *pyproject["build-system"]["requires"],
    ]
    requirements = [Requirement(name) for name in names]
    return [r for r in requirements if r.marker is None or r.marker.evaluate(IMAGE_ENVIRONMENT)]


def test_every_requirement_of_the_image_is_pinned_within_its_specifier() -> None:
    entries = _lock_entries()
    requirements = _image_requirements()
    assert {"fastapi", "onnxruntime", "onnxruntime-ep-openvino", "numpy", "setuptools"} <= {
        canonicalize_name(r.name) for r in requirements
    }
    for requirement in requirements:
        name = canonicalize_name(requirement.name)
        assert name in entries, f"{requirement} is not in {LOCK.name}: run scripts/lock.sh"
        version = entries[name][0]
        assert requirement.specifier.contains(version, prereleases=True), (
            f"{LOCK.name} pins {name}=={version}, outside {requirement}: run scripts/lock.sh"
        )


def test_every_pin_has_a_sha256_hash() -> None:
    entries = _lock_entries()
    assert len(entries) >= 20  # the serve extra's dependency tree, not a stub
    for name, (version, hashes) in entries.items():
        assert hashes, f"{name}=={version} has no --hash=sha256: in {LOCK.name}"
