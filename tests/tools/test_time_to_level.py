"""tools/time_to_level.py: the first window at a level, on curves whose answer is known."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import time_to_level as ttl  # noqa: E402


def test_first_window_at_the_level_and_its_cpu_seconds():
    # low 10, optimum 110: normalised = (r − 10) / 100; level 0.9 ⇔ r ≥ 100
    curves = np.array([[10.0, 50.0, 100.0, 120.0, 90.0],   # first at window 2 (the level itself counts)
                       [10.0, 99.9, 99.99, 80.0, 20.0],    # never
                       [200.0, 0.0, 0.0, 0.0, 0.0]])       # at once
    steps = np.array([1000, 2000, 3000, 4000, 5000])
    runs = ttl.time_to_level(curves, steps, 2e-4, 10.0, 110.0, 0.9)
    assert [r["step"] for r in runs] == [3000, None, 1000]
    assert np.isclose(runs[0]["cpu_seconds"], 0.6) and runs[1]["cpu_seconds"] is None
    assert np.isclose(runs[2]["cpu_seconds"], 0.2)
    assert ttl.time_to_level(curves, steps, None, 10.0, 110.0, 0.9)[0] == {"step": 3000, "cpu_seconds": None}


def test_bad_input_is_one_line_and_status_2(tmp_path):
    tool = [sys.executable, str(ROOT / "tools" / "time_to_level.py")]
    for args, word in (([str(tmp_path / "none")], "no bench results"), ([str(tmp_path), "--level", "nan"], "finite")):
        done = subprocess.run([*tool, *args], capture_output=True, text=True)
        assert done.returncode == 2 and word in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
