"""tools/tuning_table.py: the edge report, on hand-made tables whose edges are known."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import tuning_table  # noqa: E402


def _grid(points):
    return {json.dumps(p, sort_keys=True): 0.0 for p in points}


OLD = {"tasks": {"lqr": {"ars": {"hparams": {"horizon": 200, "step_size": 0.1},
                                 "grid": _grid([{"horizon": h, "step_size": a} for h in (50, 100, 200)
                                                for a in (0.0316, 0.1, 0.316)])}}}}
NEW = {"tasks": {"lqr": {"ars": {"hparams": {"horizon": 400, "step_size": 0.1}, "tuning_final_lower_quartile": -0.5,
                                 "axes": {"horizon": "edge: rounds", "step_size": "interior"},
                                 "grid": _grid([{"horizon": 50, "step_size": 0.1}] * 1)}}}}


def test_an_old_table_gets_its_edges_from_its_own_grid():
    assert tuning_table.old_edges(OLD["tasks"]["lqr"]["ars"]) == {"horizon": "edge", "step_size": "interior"}


def test_the_report_counts_the_new_axes_beside_the_old_edges(tmp_path):
    (tmp_path / "new.json").write_text(json.dumps(NEW))
    (tmp_path / "old.json").write_text(json.dumps(OLD))
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "tuning_table.py"), str(tmp_path / "new.json"), "--old",
                           str(tmp_path / "old.json"), "--out-json", str(tmp_path / "e.json")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "| lqr | ars | horizon = 400, step_size = 0.1 | horizon: edge: rounds, step_size: interior |" in done.stdout
    summary = json.loads((tmp_path / "e.json").read_text())["summary"]
    assert summary == {"now": {"edge: rounds": 1, "interior": 1}, "before": {"edge": 1, "interior": 1}}


def test_a_file_that_is_not_a_table_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "bad.json").write_text("[1, 2]")
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "tuning_table.py"), str(tmp_path / "bad.json")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "bad.json" in done.stderr
