"""Replaying recordings: the rerun viewer's command line and a headless screenshot of a recording.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence




LOOPBACK = "127.0.0.1"  # the viewer's servers listen here unless an address is given on purpose
# Screenshots taken at most before the last is kept even if it still differs from the one before
# (all data is in by then; three were enough for the README's run on lavapipe).
SETTLE_SHOTS = 10


def _rerun_binary() -> list[str]:
    """Command prefix that runs the rerun viewer shipped with rerun-sdk."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env and os.path.exists(env):
        return [env]
    try:
        import rerun_cli  # shipped with rerun-sdk

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.exists():
            return [str(exe)]
    except ImportError:  # pragma: no cover
        pass
    here = Path(sys.executable).parent
    for cand in (here / "rerun", here / "rerun.exe"):
        if cand.exists():
            return [str(cand)]
    found = shutil.which("rerun")
    if found:
        return [found]
    return [sys.executable, "-m", "rerun"]


def viewer_command(
    paths: Sequence[str | os.PathLike],
    web: bool = False,
    *,
    bind: str = LOOPBACK,
    web_port: int | None = None,
    grpc_port: int | None = None,
) -> list[str]:
    """Command line that opens ``paths`` in the rerun viewer.

    Several files of one run (same recording id, e.g. a resumed run) open as one
    recording.  With ``web=True`` the files are served to the web viewer instead: an
    HTTP server for the viewer page (``web_port``, rerun's default 9090) and a gRPC
    server for the data (``grpc_port``, default 9876).  The native viewer runs a gRPC
    server too, through which a client can read the recording and take screenshots.
    Both listen on ``bind``, loopback unless another address is asked for: rerun's own
    default, 0.0.0.0, would show the run to every machine that can reach this one.
    """
    cmd = _rerun_binary() + [str(p) for p in paths] + ["--bind", str(bind)]
    if grpc_port is not None:
        cmd += ["--port", str(int(grpc_port))]
    if web:
        cmd.append("--web-viewer")
        if web_port is not None:
            cmd += ["--web-viewer-port", str(int(web_port))]
    return cmd


def _free_port(host: str = LOOPBACK) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def _log_tail(log: Any) -> str:
    log.seek(0)
    text = log.read().decode("utf-8", "replace")
    return re.sub(r"\x1b\[[0-9;]*m", "", text).strip()[-2000:]


def _last_step(paths: Sequence[str | os.PathLike]) -> int | None:
    """The largest ``step`` time in the files (``None`` without that timeline): the viewer
    has loaded the run once its ``step`` timeline reaches it."""
    from npgpe.recording.recorder import recorded_until

    return max(recorded_until(paths).values(), default=None)


def _feed(pipe: Any, paths: Sequence[str | os.PathLike]) -> None:
    """Write the files one after the other into the viewer's stdin (concatenated .rrd
    streams decode as one), then close it."""
    try:
        for path in paths:
            with open(path, "rb") as source:
                shutil.copyfileobj(source, pipe, 1 << 20)
    except OSError:  # the viewer exited; its log says why
        pass
    finally:
        try:
            pipe.close()
        except OSError:
            pass


def stop_viewer(viewer: subprocess.Popen) -> None:
    """End a viewer started in its own process group: SIGTERM, then SIGKILL after 10 s."""
    os.killpg(viewer.pid, signal.SIGTERM)
    try:
        viewer.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(viewer.pid, signal.SIGKILL)
        viewer.wait()


def _headless_command(port: int, renderer: str, window_size: str) -> list[str]:
    """The headless viewer reading one stream from stdin, its gRPC server on loopback ``port``."""
    return viewer_command(["-"], grpc_port=port) + [
        "--headless",
        "--hide-welcome-screen",
        "--renderer",
        renderer,
        "--window-size",
        window_size,
    ]


def _start_viewer(
    cmd: list[str], log: Any, paths: Sequence[str | os.PathLike]
) -> tuple[subprocess.Popen, threading.Thread]:
    """The viewer in its own process group, its log (errors only) into ``log``, and the thread
    that writes ``paths`` into its stdin."""
    env = {**os.environ, "RUST_LOG": "error"}
    viewer = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=log, stderr=log, env=env, start_new_session=True
    )
    feeder = threading.Thread(target=_feed, args=(viewer.stdin, list(paths)), daemon=True)
    feeder.start()
    return viewer, feeder


def _shown_timeline(state: Any) -> tuple[Any, Any] | None:
    """The shown recording and its ``step`` timeline (else its first), once it has data."""
    shown = [r for r in state.recordings if r.store_id == state.active_recording] or state.recordings
    if not shown or not shown[0].timelines:
        return None
    line = next((t for t in shown[0].timelines if t.name == "step"), shown[0].timelines[0])
    return (shown[0], line) if line.end is not None else None


def _connect(client_class: Any, port: int, check: Callable[[str], None]) -> Any:
    """A viewer-control client on ``port``, once the viewer answers (its server is up)."""
    while True:
        try:
            client = client_class.connect(f"rerun+http://{LOOPBACK}:{port}/proxy")
            client.get_state()
            return client
        except ConnectionError:
            check("waiting for the viewer to start")
            time.sleep(0.1)


def _wait_loaded(
    client: Any, feeder: threading.Thread, last_step: int | None, check: Callable[[str], None]
) -> tuple[Any, Any]:
    """The shown recording and its timeline, once all is written and the viewer holds the files' last step."""
    while True:
        shown = _shown_timeline(client.get_state())
        if not feeder.is_alive() and shown is not None and (
            last_step is None or (shown[1].name == "step" and shown[1].end >= last_step)
        ):
            return shown
        check("waiting for the recording to load")
        time.sleep(0.1)


def _settled_screenshot(client: Any, check: Callable[[str], None]) -> bytes:
    """Screenshots until two in a row are identical (the views have drawn what arrived last), at most
    ``SETTLE_SHOTS`` after the first; the last one."""
    image, previous = client.take_screenshot(), b""
    for _ in range(SETTLE_SHOTS):
        if image == previous:
            break
        check("waiting for the views to finish drawing")
        image, previous = client.take_screenshot(), image
    return image


def screenshot(
    paths: Sequence[str | os.PathLike],
    png_path: str | os.PathLike,
    *,
    timeout: float = 120.0,
    window_size: str = "1280x720",
    renderer: str = "vulkan",
) -> Path:
    """Render ``paths`` headless with the rerun viewer and save a PNG of the whole recording.

    Why not rerun's ``--screenshot-to``: it captures within a second of start, whatever has
    arrived by then, and rerun 0.41 opens an ``.rrd`` file with a footer lazily, fetching
    only the chunks the views ask for at the time cursor. A long recording was captured
    with empty plots.  Here the files are streamed whole into the headless viewer's stdin,
    which loads every chunk; the viewer is driven through rerun's viewer-control client on
    a free loopback port: once the stream is written and the viewer's ``step`` timeline
    reaches the files' last step, the time cursor goes there (the robot's final pose), and
    screenshots are taken until two in a row are identical, i.e. the views have drawn it all.

    The viewer's toast notifications repeat its own log lines (graphics backend, "software
    rasterizer detected") over the plots, so its log level is set to errors only; a real
    error still shows.

    Needs a Vulkan driver (on Debian/Ubuntu: ``apt-get install mesa-vulkan-drivers``,
    which provides the lavapipe software renderer).  Raises ``RuntimeError`` if the
    viewer fails or gives no image, ``subprocess.TimeoutExpired`` on timeout.
    """
    from rerun.experimental import ViewerClient

    png = Path(png_path)
    png.parent.mkdir(parents=True, exist_ok=True)
    if png.exists():
        png.unlink()
    deadline = time.monotonic() + timeout
    last_step = _last_step(paths)
    port = _free_port()
    cmd = _headless_command(port, renderer, window_size)
    with tempfile.TemporaryFile() as log:
        viewer, feeder = _start_viewer(cmd, log, paths)

        def check(what: str) -> None:
            if viewer.poll() is not None:
                raise RuntimeError(f"rerun screenshot failed (rc={viewer.returncode}): {_log_tail(log)}")
            if time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(cmd, timeout, output=f"{what}: {_log_tail(log)}")

        try:
            client = _connect(ViewerClient, port, check)
            recording, line = _wait_loaded(client, feeder, last_step, check)
            if line.time_type == "sequence":
                client.set_time(line.name, sequence=line.end, play_state="paused", recording=recording.store_id)
            image = _settled_screenshot(client, check)
        except ConnectionError as error:
            check("talking to the viewer")
            raise RuntimeError(f"rerun screenshot failed: {error}; viewer log: {_log_tail(log)}") from None
        finally:
            stop_viewer(viewer)
            feeder.join(timeout=10)
    if not image:
        raise RuntimeError("rerun screenshot failed: the viewer gave no image")
    png.write_bytes(image)
    return png
