"""``npgpe replay DIR --web`` in a real browser: Debian's Chromium, headless, driven by Playwright.

The web viewer draws with WebGL where the native viewer draws with Vulkan, and the two have drawn one
recording differently: the web viewer's 3D view once showed the floor over all but the top of the crawler
(a 20 km floor box; see ``PLANE_TILE`` in npgpe/recording/geometry.py). Slow: the viewer takes ~50 s to
load on Chromium's software renderer (SwiftShader).
"""

from __future__ import annotations

import importlib.util
import io
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from npgpe.cli import main
from test_cli import _free_ports

CHROMIUM = Path("/usr/bin/chromium")  # the system's browser: no `playwright install` download
LOAD_TIMEOUT = 120.0  # s for the page to draw the whole run (it takes ~50 s)
POLL = 3.0  # s between screenshots while it loads
VIEWPORT = {"width": 1280, "height": 720}
# WebGL on the CPU, Chromium's SwiftShader: asked for, since from M139 Chromium no longer falls back to it
# for WebGL (https://chromeenterprise.google/policies/#EnableUnsafeSwiftShader).
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec("playwright") is None,
                       reason="playwright is not installed (pip install -e '.[browser]'; no `playwright install`: "
                              "the test drives /usr/bin/chromium)"),
    pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium (Debian: apt-get install chromium)"),
]


def _crawler_colors() -> dict[str, np.ndarray]:
    """RGB (0-255) of the crawler's first arm link, its tip and its floor, as geometry.py records them."""
    import mujoco
    from crawler_mjcf import MODEL_PATH

    from npgpe.recording.geometry import geom_shapes

    shapes = {s["name"]: s for s in geom_shapes(mujoco.MjModel.from_xml_path(str(MODEL_PATH)))}
    return {name: shapes[name]["rgba"][:3] * 255 for name in ("link1", "tip", "floor")}


def _like(pixels: np.ndarray, color: np.ndarray) -> np.ndarray:
    """Pixels of ``color`` under the viewer's shading: the same direction in RGB, at least 30 % as bright."""
    norm = np.linalg.norm(pixels, axis=-1) + 1e-9
    return (pixels @ color / (norm * np.linalg.norm(color)) > 0.995) & (norm > 0.3 * np.linalg.norm(color))


def _regions(png: bytes) -> tuple[np.ndarray, list[np.ndarray]]:
    """The 3D view and the five visible plots of the default blueprint (3D view on the left 3/5)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float)
    h, w, _ = img.shape
    plots = img[int(0.06 * h):int(0.955 * h), int(0.62 * w):]
    return img[int(0.1 * h):int(0.95 * h), :int(0.58 * w)], np.array_split(plots, 5, axis=0)


def _plots_drawn(plots: list[np.ndarray]) -> bool:
    """Each plot holds a line of its first series' colour (the same colour for any series count)."""
    from npgpe.recording.geometry import series_colors

    first = series_colors(2)[0].astype(float)
    return all((np.linalg.norm(plot - first, axis=-1) < 40).sum() > 100 for plot in plots)


def _loaded_screenshot(page, shot: Path) -> bytes:
    """A screenshot once every plot is drawn and two screenshots POLL s apart are the same; else a failure
    after LOAD_TIMEOUT s, the last screenshot kept at ``shot``."""
    deadline, previous = time.monotonic() + LOAD_TIMEOUT, b""
    while True:
        png = page.screenshot()
        shot.write_bytes(png)
        if png == previous and _plots_drawn(_regions(png)[1]):
            return png
        assert time.monotonic() < deadline, f"the web viewer did not finish drawing in {LOAD_TIMEOUT:.0f} s: {shot}"
        previous = png
        time.sleep(POLL)


def _serve(run: Path, log: Path) -> subprocess.Popen:
    """``npgpe replay RUN --web`` on free ports, in a process group of its own; its output (and the
    viewer's) into ``log``, a file: a pipe nobody reads could fill and stall the viewer."""
    web_port, grpc_port = _free_ports(2)
    with open(log, "w") as out:
        return subprocess.Popen([sys.executable, "-m", "npgpe.cli", "replay", str(run), "--web", "--web-port",
                                 str(web_port), "--grpc-port", str(grpc_port)], stdout=out, stderr=out,
                                start_new_session=True)


def _url(server: subprocess.Popen, log: Path) -> str:
    """The web viewer's address, from the line npgpe prints before it starts the viewer."""
    deadline = time.monotonic() + 30
    while not (found := re.search(r"web viewer at (http://\S+)", log.read_text())):
        assert server.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    return found.group(1)


def _stop(server: subprocess.Popen) -> None:
    """SIGTERM to npgpe, which takes its viewer down with it; a failure if either is still running 30 s
    later (both are then killed)."""
    import psutil

    viewers = psutil.Process(server.pid).children(recursive=True)
    server.send_signal(signal.SIGTERM)
    try:
        server.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
        raise
    finally:
        _, alive = psutil.wait_procs(viewers, timeout=30)
        for viewer in alive:
            viewer.kill()
    assert not alive, f"left running: {alive}"


def test_web_viewer_draws_the_plots_and_the_robot(tmp_path):
    """A recorded 2000-step crawler run (seconds), served and opened in headless Chromium: every plot drawn,
    and the 3D view draws the robot on its floor: the arm, the tip that touches the floor and the floor's
    grid lines (the floor box once covered the tip, the grid and all of the robot but the top of the arm)."""
    from playwright.sync_api import sync_playwright

    run = tmp_path / "run"
    assert main(["train", "--task", "crawler", "--learner", "npg-u", "--steps", "2000", "--trials", "2", "--record",
                 "--out", str(run), "--workers", "1", "--quiet"]) == 0
    log, shot = tmp_path / "replay.log", tmp_path / "web.png"
    server = _serve(run, log)
    try:
        url = _url(server, log)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(url)
                png = _loaded_screenshot(page, shot)
            finally:
                browser.close()
    finally:
        _stop(server)
    view, _ = _regions(png)
    colors = _crawler_colors()
    assert view.std(axis=(0, 1)).max() > 10, f"the 3D view is one colour: {shot}"
    arm = int(_like(view, colors["link1"]).sum())
    # The tip (rgba 0.1 0.1 0.1, the only thing that dark on the white background) rests on the floor.
    tip = int((view.max(axis=-1) < 1.75 * colors["tip"].max()).sum())
    grid = float((np.linalg.norm(view - np.round(colors["floor"] * 0.7), axis=-1) < 12).mean())  # floor_grid's shade
    assert arm > 100 and tip > 20 and grid > 0.01, f"arm {arm} px, tip {tip} px, grid lines {grid:.1%}: {shot}"
