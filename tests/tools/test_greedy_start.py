"""tools/greedy_start.py: the greedy speed from rest is the run's own, and bad input is one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import npgpe

ROOT = Path(__file__).resolve().parents[2]


def _tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "greedy_start.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_from_rest_is_the_runs_greedy_speed(tmp_path):
    result = npgpe.train({"task": "crawler", "learner": "npg-u", "steps": 300, "trials": 2, "seed": 3,
                          "greedy_steps": 60}, out=tmp_path / "run")
    out = _tool(str(tmp_path / "run"), "--steps", "60", "--count", "60", "--kick-steps", "30")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 2
    for k, line in enumerate(lines):
        rest = float(line.split("from rest ")[1].split(" m/s")[0])
        assert rest == pytest.approx(result["greedy_average_reward_per_trial"][k] / 0.2, abs=5e-4)


@pytest.mark.parametrize("args, words", [(["--count", "0"], "--count"), ([], "does not exist")])
def test_bad_input_is_one_line(tmp_path, args, words):
    out = _tool(str(tmp_path / "missing"), *args)
    assert out.returncode == 2 and words in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
