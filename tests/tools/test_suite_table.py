"""tools/suite_table.py: a suite run's row holds its result.json's numbers, and bad input is one line."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

import npgpe

ROOT = Path(__file__).resolve().parents[2]


def _tool(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "suite_table.py"), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_a_row_holds_the_runs_greedy_and_training_returns(tmp_path):
    run = tmp_path / "swimmer-ars"
    npgpe.train({"task": "swimmer", "learner": "ars", "steps": 3000, "trials": 2, "seed": 5}, out=run)
    done = _tool(run, tmp_path / "unfinished", "--out-json", tmp_path / "t.json")
    assert done.returncode == 0, done.stderr
    table = json.loads((tmp_path / "t.json").read_text())
    result = json.loads((run / "result.json").read_text())
    (row,) = table["rows"]
    assert row["greedy_return_per_trial"] == result["greedy_average_reward_per_trial"]
    g = result["greedy_average_reward_per_trial"]
    assert abs(row["greedy_return"]["mean"] - statistics.fmean(g)) < 1e-12
    assert abs(row["greedy_return"]["se"] - statistics.stdev(g) / 2 ** 0.5) < 1e-12
    assert table["unfinished"] == [str(tmp_path / "unfinished")]
    assert f"| ars | 2 × 3,000 | {statistics.fmean(g):.1f} ± " in done.stdout
    assert row["cpu_seconds_per_trial_step"] == result["train_cpu_seconds"] / (3000 * 2)
    assert f"| {result['cpu_seconds_per_trial_step'] * 1e3:.3g} |" in done.stdout
    import numpy as np
    scale = np.load(run / "curves.npz")["scale_path"]  # (K, windows, ·): the exploration std along the run
    assert row["exploration_std"] == {"first_window_median": float(np.median(scale[:, 0])),
                                      "last_window_median": float(np.median(scale[:, -1])),
                                      "last_window_largest": float(scale[:, -1].max())}
    finer = _tool(run, "--out-json", tmp_path / "t4.json", "--digits", 4)  # the crawler's m/step scale
    assert finer.returncode == 0 and f"| {statistics.fmean(g):.4f} ± " in finer.stdout
    assert ", ".join(f"{x:.4f}" for x in g) in finer.stdout
    bad = _tool(run, "--out-json", tmp_path / "t5.json", "--digits", -1)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--digits" in bad.stderr
    assert not (tmp_path / "t5.json").exists()


def test_no_finished_run_is_one_line_and_exit_2(tmp_path):
    done = _tool(tmp_path / "nothing", "--out-json", tmp_path / "t.json")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "no result.json" in done.stderr
    assert not (tmp_path / "t.json").exists()


def test_keep_carries_the_rows_of_an_earlier_table_that_no_run_replaces(tmp_path):
    runs = {}
    for learner in ("ars", "snes"):
        runs[learner] = tmp_path / f"swimmer-{learner}"
        npgpe.train({"task": "swimmer", "learner": learner, "steps": 2000, "trials": 2, "seed": 6}, out=runs[learner])
    assert _tool(runs["ars"], runs["snes"], "--out-json", tmp_path / "old.json").returncode == 0
    old = {r["learner"]: r for r in json.loads((tmp_path / "old.json").read_text())["rows"]}
    again = _tool(runs["ars"], "--out-json", tmp_path / "new.json", "--keep", tmp_path / "old.json")
    assert again.returncode == 0, again.stderr
    new = {r["learner"]: r for r in json.loads((tmp_path / "new.json").read_text())["rows"]}
    assert new["snes"]["kept_from"] == str(tmp_path / "old.json") and "kept_from" not in new["ars"]
    assert new["snes"]["greedy_return"] == old["snes"]["greedy_return"] and len(new) == 2
    (tmp_path / "bad.json").write_text('{"rows": [1]}')
    bad = _tool(runs["ars"], "--out-json", tmp_path / "x.json", "--keep", tmp_path / "bad.json")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "not a table" in bad.stderr
    assert not (tmp_path / "x.json").exists()


def test_a_diverged_run_is_a_row_that_says_so(tmp_path):
    """VPG(w)'s generic defaults on Swimmer, seed 3000: the trace overflows at step 29 (measured)."""
    run = tmp_path / "swimmer-vpg-w"
    npgpe.train({"task": "swimmer", "learner": "vpg-w", "steps": 300, "trials": 1, "seed": 3000}, out=run)
    done = _tool(run, "--out-json", tmp_path / "t.json")
    assert done.returncode == 0, done.stderr
    (row,) = json.loads((tmp_path / "t.json").read_text())["rows"]
    assert row["diverged"] and "not finite" in row["stop_reason"]
    assert "| vpg-w | 1 × 300 | diverged (vpg-w: trace of trial 0 is not finite" in done.stdout
