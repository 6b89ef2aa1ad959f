"""The page at `/`: its headers and assets over HTTP, then the page itself in a real Chromium.

The browser tests drive Debian's `chromium` through the `playwright` package (never `playwright install`,
which downloads a browser of its own); scripts/test.sh installs both, so CI runs them. Run here without them,
they try to install them (pip; apt-get when root) and skip, naming what is missing, when that fails.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.conftest import KITTI_LEFT
from tests.service.conftest import ServerProcess

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # The webcam test: a generated test pattern as the camera, permission granted without a prompt.
    "--use-fake-device-for-media-stream",
    "--use-fake-ui-for-media-stream",
]
REQUIRED_CSP = (
    "default-src 'self'",
    "script-src 'self'",
    "img-src 'self' blob: data:",
    "connect-src 'self'",
    "object-src 'none'",
    "frame-ancestors 'none'",
)
CONTENT_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html"}
TIMEOUT_MS = 60_000


class _AssetParser(HTMLParser):
    """Collects the URLs of <script src> and <link href>."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        wanted = {"script": "src", "link": "href"}.get(tag)
        for name, value in attrs:
            if name == wanted and value:
                self.urls.append(value)
            if name == "style":
                raise AssertionError(f"inline style attribute on <{tag}>: the CSP forbids it")


def _referenced_assets(base_url: str, html: str) -> list[str]:
    """Every same-origin asset the page loads: its <script>/<link> URLs and the scripts' static imports."""
    parser = _AssetParser()
    parser.feed(html)
    pending = [url for url in parser.urls if not url.startswith("data:")]
    seen: list[str] = []
    while pending:
        url = pending.pop()
        if url in seen:
            continue
        seen.append(url)
        if url.endswith(".js"):
            source = httpx.get(base_url + url, timeout=10).text
            pending += re.findall(r'^import[^"\n]*from\s*"(/static/[^"]+)"', source, flags=re.MULTILINE)
    return seen


def test_page_headers_and_assets(server: ServerProcess) -> None:
    page = httpx.get(server.base_url + "/", timeout=10)
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "<title>monoResMatch depth</title>" in page.text
    assert "<script>" not in page.text and "<style" not in page.text  # no inline script or style
    csp = [d.strip() for d in page.headers["content-security-policy"].split(";")]
    for directive in REQUIRED_CSP:
        assert directive in csp
    assert "unsafe-inline" not in page.headers["content-security-policy"]
    assert page.headers["x-content-type-options"] == "nosniff"

    assets = _referenced_assets(server.base_url, page.text)
    assert {"/static/app.js", "/static/style.css", "/static/vendor/three/three.module.min.js"} <= set(assets)
    for url in assets:
        answer = httpx.get(server.base_url + url, timeout=10)
        assert answer.status_code == 200, url
        assert answer.headers["content-type"].startswith(CONTENT_TYPES[Path(url).suffix]), url
        assert answer.headers["x-content-type-options"] == "nosniff", url
        assert answer.headers["content-security-policy"] == page.headers["content-security-policy"], url
    licence = httpx.get(server.base_url + "/static/vendor/three/LICENSE", timeout=10)
    assert licence.status_code == 200 and "MIT License" in licence.text

    missing = httpx.get(server.base_url + "/static/nothing-here.js", timeout=10)
    assert missing.status_code == 404 and missing.json()["detail"] == "Not Found"
    assert "/" not in httpx.get(server.base_url + "/openapi.json", timeout=10).json()["paths"]


# ---- In a real browser.


def _ensure_playwright() -> Any:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        install = [sys.executable, "-m", "pip", "install", "-q", "playwright"]
        done = subprocess.run(install, capture_output=True, text=True, timeout=300, check=False)
        if done.returncode != 0:
            pytest.skip(f"the playwright package cannot be installed: {done.stderr.strip()[-300:]}")
        from playwright.sync_api import sync_playwright
    return sync_playwright


def _ensure_chromium() -> None:
    if CHROMIUM.exists():
        return
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        pytest.skip(f"{CHROMIUM} missing, and no root apt-get to install it (apt-get install chromium)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for command in (["apt-get", "update", "-q"], ["apt-get", "install", "-y", "-q", "chromium"]):
        done = subprocess.run(command, capture_output=True, text=True, timeout=900, env=env, check=False)
        if done.returncode != 0:
            pytest.skip(f"chromium cannot be installed ({' '.join(command)}): {done.stderr.strip()[-300:]}")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_playwright = _ensure_playwright()
    _ensure_chromium()
    with sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield instance
        finally:
            instance.close()


class ConsoleErrors:
    """The page's console errors and uncaught exceptions (a CSP violation is a console error)."""

    def __init__(self, page: Any) -> None:
        self.messages: list[str] = []
        page.on("console", lambda msg: msg.type == "error" and self.messages.append(f"console: {msg.text}"))
        page.on("pageerror", lambda exc: self.messages.append(f"pageerror: {exc}"))


@pytest.fixture
def page(browser: Any, server: ServerProcess) -> Iterator[tuple[Any, ConsoleErrors]]:
    context = browser.new_context(viewport={"width": 1100, "height": 900}, accept_downloads=True)
    tab = context.new_page()
    errors = ConsoleErrors(tab)
    tab.goto(server.base_url + "/")
    tab.wait_for_selector("body[data-ready=true]", state="attached", timeout=TIMEOUT_MS)
    try:
        yield tab, errors
    finally:
        context.close()


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def _json_map(server: ServerProcess, query: str = "") -> dict[str, Any]:
    files = {"image": (KITTI_LEFT.name, KITTI_LEFT.read_bytes(), "image/png")}
    answer = httpx.post(f"{server.base_url}/v1/depth?format=json{query}", files=files, timeout=60)
    assert answer.status_code == 200, answer.text
    return dict(json.loads(answer.content))


def _upload(tab: Any) -> None:
    tab.set_input_files("#file", str(KITTI_LEFT))
    tab.wait_for_selector("body[data-state=done]", state="attached", timeout=TIMEOUT_MS)


def _download(tab: Any, selector: str) -> bytes:
    with tab.expect_download(timeout=TIMEOUT_MS) as info:
        tab.click(selector)
    return Path(info.value.path()).read_bytes()


def _wait_until(condition: Callable[[], bool], tab: Any, timeout_s: float = TIMEOUT_MS / 1000) -> None:
    """Poll `condition` from here (the CSP forbids the string evaluation `wait_for_function` needs)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        tab.wait_for_timeout(100)


def _check_colour_bar(tab: Any, stats: dict[str, float], unit: str) -> None:
    for end in ("min", "max"):
        shown = tab.locator(f"#bar-{end}")
        assert float(shown.get_attribute("data-value")) == stats[end]
        assert float(shown.inner_text()) == pytest.approx(stats[end], rel=1e-3)  # 4 significant digits
    assert f"({unit})" in tab.inner_text("#bar-unit")


def test_page_upload_result_and_downloads(page: tuple[Any, ConsoleErrors], server: ServerProcess) -> None:
    tab, errors = page
    assert "untrained" in tab.inner_text("#warning") and tab.is_visible("#warning")
    _upload(tab)
    expected = _json_map(server)

    map_pixels = _pixels(tab.locator("#map").screenshot())
    assert map_pixels.std() > 10, "the colour map is blank"
    cloud = _pixels(tab.locator("#cloud canvas").screenshot())
    assert cloud.std() > 5, "the point cloud is blank"
    assert int(tab.get_attribute("#cloud", "data-points")) > 10_000
    _check_colour_bar(tab, expected["stats"], "px")
    assert float(tab.inner_text("#inference-ms")) > 0
    assert tab.inner_text("#image-size") == f"{expected['width']}×{expected['height']}"

    tab.hover("#input-image")
    assert tab.inner_text("#hover").endswith(" px")
    box = tab.locator("#cloud canvas").bounding_box()
    tab.mouse.move(box["x"] + 100, box["y"] + 100)
    tab.mouse.down()
    tab.mouse.move(box["x"] + 300, box["y"] + 160, steps=5)
    tab.mouse.up()
    rotated = _pixels(tab.locator("#cloud canvas").screenshot())
    assert np.abs(rotated - cloud).mean() > 1, "dragging did not rotate the point cloud"

    values = np.frombuffer(base64.b64decode(expected["data_base64"]), "<f4")
    values = values.reshape(expected["height"], expected["width"])
    png = Image.open(io.BytesIO(_download(tab, "#download-png")))
    assert png.mode == "I;16"
    np.testing.assert_allclose(np.asarray(png) / 256, values, atol=0.5 / 256 + 1e-6)
    npy = np.load(io.BytesIO(_download(tab, "#download-npy")), allow_pickle=False)
    np.testing.assert_array_equal(npy, values)
    _check_ply(tab)
    assert errors.messages == []


def _check_ply(tab: Any) -> None:
    """A PLY file when the server offers format=ply; until then, the button's request is format=ply."""
    assert "format=ply" in tab.get_attribute("#download-ply", "data-url")
    if tab.is_disabled("#download-ply"):
        assert "format=ply" in tab.inner_text("#ply-note")
        return
    assert _download(tab, "#download-ply").startswith(b"ply\n")


def test_page_depth_with_focal_length(page: tuple[Any, ConsoleErrors], server: ServerProcess) -> None:
    tab, errors = page
    _upload(tab)
    tab.fill("#focal", "721.5")
    tab.locator("#focal").dispatch_event("change")
    tab.wait_for_selector("#bar-unit:has-text('(m)')", timeout=TIMEOUT_MS)
    tab.wait_for_selector("body[data-state=done]", state="attached", timeout=TIMEOUT_MS)
    _check_colour_bar(tab, _json_map(server, "&quantity=depth&focal_px=721.5")["stats"], "m")
    assert "focal_px=721.5" in tab.get_attribute("#download-npy", "data-url")
    assert errors.messages == []


def test_page_webcam_frames_per_second(page: tuple[Any, ConsoleErrors]) -> None:
    tab, errors = page
    tab.click("#webcam")
    _wait_until(lambda: int(tab.get_attribute("#fps", "data-frames") or 0) >= 3, tab)
    assert float(tab.get_attribute("#fps", "data-fps")) > 0
    assert "frames/s" in tab.inner_text("#fps")
    assert tab.inner_text("#image-size") == "640×480"
    tab.click("#webcam")
    assert tab.inner_text("#webcam") == "Start webcam"
    assert errors.messages == []


def test_page_shows_the_servers_reason_for_a_bad_upload(
    page: tuple[Any, ConsoleErrors], tmp_path: Path
) -> None:
    tab, errors = page
    not_an_image = tmp_path / "notes.png"
    not_an_image.write_text("<script>alert(1)</script> not an image")
    tab.set_input_files("#file", str(not_an_image))
    tab.wait_for_selector("body[data-state=failed]", state="attached", timeout=TIMEOUT_MS)
    assert "415" in tab.inner_text("#error") and "not an image" in tab.inner_text("#error")
    assert tab.is_hidden("#result")
    # The browser's own network log line for the 415, and nothing else (no exception, no CSP violation).
    assert all("status of 415" in message for message in errors.messages), errors.messages


def test_page_shows_the_focal_used_and_its_source(
    page: tuple[Any, ConsoleErrors], server: ServerProcess
) -> None:
    tab, errors = page
    _upload(tab)
    assert tab.inner_text("#focal-source") == "assumed"  # a PNG without EXIF
    assert float(tab.inner_text("#focal-used")) == pytest.approx(_json_map(server)["focal_px"], rel=1e-3)
    assert float(tab.inner_text("#aspect-stretch")) == pytest.approx(
        _json_map(server)["aspect_stretch"], rel=1e-5
    )
    tab.fill("#focal", "721.5")
    tab.locator("#focal").dispatch_event("change")
    tab.wait_for_selector("#focal-source:has-text('request')", timeout=TIMEOUT_MS)
    assert float(tab.inner_text("#focal-used")) == pytest.approx(721.5, rel=1e-3)
    assert errors.messages == []
