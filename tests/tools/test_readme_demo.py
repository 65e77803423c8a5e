"""The README's main job, rerun as the README writes it: the same numbers as the file the README's
quotes are checked against (tests/tools/test_doc_numbers.py), so a change that moves this
fixed-seed result fails here until `python tools/readme_demo.py` regenerates the file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_readme_demo_gives_the_numbers_the_readme_quotes(tmp_path):
    out = tmp_path / "demo.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "readme_demo.py"), "--run", str(tmp_path / "demo"),
                           "--out-json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-2000:]
    fresh, stored = json.loads(out.read_text()), json.loads((ROOT / "docs" / "results" / "readme_demo.json").read_text())
    for key in ("command", "config", "final_m_per_step", "greedy_m_per_s", "greedy_once_moving_m_per_s",
                "trials_crawling_greedy", "empirical_optimum_m_per_step"):
        assert fresh[key] == stored[key], f"{key}: the demo gives {fresh[key]}, docs/results/readme_demo.json says {stored[key]}"
    assert (tmp_path / "demo" / "run.rrd").stat().st_size > 0
    assert (tmp_path / "demo" / "learning_curve.png").stat().st_size > 0
