"""tools/bench_sac.py: bad input is one line and exit 2, before any SAC is built (the timing itself needs
torch and sbx, which the project does not install; docs/LEADERBOARD.md quotes its measurement)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("args, says", [
    (["--task", "nope"], "nope"),
    (["--warmup", "50"], "--warmup"),
    (["--steps", "300", "--warmup", "295"], "--warmup"),
    (["--repeats", "0"], "--repeats"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    out = tmp_path / "sac.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_sac.py"), *args, "--out-json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and says in done.stderr, done.stderr
    assert not out.exists()
