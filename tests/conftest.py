"""Fixtures shared by the test modules."""

from __future__ import annotations

import functools
import sys
import threading
import time
import warnings
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np
import pytest

# Test modules share helpers across the folders (test_faults uses test_cli's, test_cli test_recording's):
# every folder on the path, so a subset of the folders imports them as the whole suite does.
for _folder in sorted(p for p in Path(__file__).resolve().parent.iterdir() if p.is_dir() and p.name != "__pycache__"):
    if str(_folder) not in sys.path:
        sys.path.append(str(_folder))


@pytest.fixture(scope="module", autouse=True)
def no_threads_left_behind():
    """After each test module: a Recorder left open (its "rrd-writer" thread) fails it; another new
    non-daemon thread is reported. (rerun's own threads are native, unseen by ``threading``, and outlive
    ``disconnect()``, so they cannot be checked here.)"""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        left = [t for t in set(threading.enumerate()) - before
                if t.is_alive() and (t.name.startswith("rrd-writer") or not t.daemon)]
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    writers = [t.name for t in left if t.name.startswith("rrd-writer")]
    assert not writers, f"recordings left open (close every Recorder): {writers}"
    if left:
        warnings.warn(f"threads left running by this module: {[t.name for t in left]}", pytest.PytestWarning)


@functools.cache
def _why_no_headless_gl() -> str | None:
    """Why this machine cannot render headless (no EGL / OSMesa library), or None."""
    from npgpe.integrations import gymnasium as envs
    from tasks import crawler

    try:
        envs.HeadlessRenderer(crawler.load_model(), 8, 8).close()
    except RuntimeError as error:
        return str(error)
    return None


@pytest.fixture
def headless_gl_missing() -> str | None:
    """The reason headless rendering is unavailable here, or None."""
    return _why_no_headless_gl()


@pytest.fixture
def headless_gl(headless_gl_missing) -> None:
    """Skips the test, with the reason, where headless rendering is unavailable."""
    if headless_gl_missing:
        pytest.skip(headless_gl_missing)


@pytest.fixture
def perceptron_rewards():
    """rewards(env, w, steps): the per-step rewards of the sigmoid perceptron u = σ(W [o, 1]) (W of
    shape (n_controls, n_observations + 1)) stepped by hand through a crawler's dm_control environment
    from its reset; written here, not taken from npgpe.controllers, so tests check the library against it."""
    def rewards(env, w, steps: int) -> np.ndarray:
        obs = env.reset().observation["joints"]
        out = []
        for _ in range(steps):
            step = env.step(1.0 / (1.0 + np.exp(-(w @ np.append(obs, 1.0)))))
            out.append(step.reward)
            obs = step.observation["joints"]
        return np.asarray(out)
    return rewards


_SPIN_SECONDS = 30.0  # CPU seconds after which a process left behind is named


def pytest_terminal_summary(terminalreporter):
    """Processes the suite started and left running, with their CPU time, so that a run that slowed
    or hung says what was still running (Ray's and the worker pools' servers are expected; a process
    that has spent minutes of CPU is not)."""
    try:
        import psutil
    except ImportError:
        return
    busy = []
    for child in psutil.Process().children(recursive=True):
        try:
            cpu = sum(child.cpu_times()[:2])
            if cpu > _SPIN_SECONDS:
                busy.append(f"pid {child.pid}, {cpu:.0f} s CPU: {' '.join(child.cmdline())[:160]}")
        except psutil.Error:
            continue
    if busy:
        terminalreporter.write_sep("-", f"processes left running with more than {_SPIN_SECONDS:.0f} s of CPU")
        for line in busy:
            terminalreporter.write_line(line)
