"""tools/leaderboard_all.py: the leaderboard's stages as one command; each budget's bench reads the table
tuned at that budget, each later budget is tuned around the first's choices, a rerun runs nothing, and bad
input is one line and exit 2 before anything is written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOL = [sys.executable, str(ROOT / "tools" / "leaderboard_all.py")]


def _run(*args, timeout=900):
    return subprocess.run([*TOOL, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_the_stages_chain_each_budgets_table_into_its_bench(tmp_path):
    done = _run("--out", str(tmp_path / "board"), "--no-sb3", "--budgets", "300,500", "--dry-run")
    assert done.returncode == 0, done.stderr
    stages = dict(line.split(": ", 1) for line in done.stdout.splitlines())
    assert list(stages) == ["tune300", "tune500", "bench300", "bench500", "report"]
    board = tmp_path / "board"
    assert "--hparams" not in stages["tune300"].split()
    assert f"--hparams {board / 'tune300' / 'hparams.json'}" in stages["tune500"]
    for budget in (300, 500):
        assert f"--budget {budget} --seeds 20 --split-runs 50 --hparams {board / f'tune{budget}' / 'hparams.json'}" \
            in stages[f"bench{budget}"]
    assert f"--report {board / 'bench300'} {board / 'bench500'} --doc {ROOT / 'docs' / 'LEADERBOARD.md'}" \
        in stages["report"] and "PPO and SAC not run" in stages["report"]
    assert not board.exists()


def test_ppo_and_sac_are_tuned_at_the_first_budget_then_around_it_and_sac_can_be_reduced(tmp_path):
    board = tmp_path / "board"
    done = _run("--out", str(board), "--budgets", "300,500", "--sac-budgets", "300", "--sac-runs", "5", "--dry-run")
    assert done.returncode == 0, done.stderr
    stages = dict(line.split(": ", 1) for line in done.stdout.splitlines())
    assert [k for k in stages if k.startswith(("ppo", "sac"))] == \
        ["ppo-tune300", "ppo-tune500", "ppo-bench300", "ppo-bench500", "sac-tune300", "sac-bench300"]
    assert "--reduced" not in stages["ppo-tune300"] and "--around" not in stages["ppo-tune300"]
    assert f"--around {board / 'ppo-tune300' / 'hparams.json'}" in stages["ppo-tune500"]
    assert stages["sac-tune300"].endswith("--reduced") and "--runs 5 --split-runs 13" in stages["sac-bench300"]
    assert "--runs 20 --split-runs 50" in stages["ppo-bench300"]  # the split rule as lane 1's, in proportion
    assert "5 held-out runs (13 where they split)" in stages["report"] and "no --split-runs" not in stages["report"]
    assert f"--tuned {board / 'ppo-tune500' / 'hparams.json'}" in stages["ppo-bench500"]
    assert "not run at 500 steps (cost)" in stages["report"] and str(board / "sac-bench300") in stages["report"]


def test_a_relative_out_is_the_callers_and_a_failing_stage_is_exit_1(tmp_path):
    (tmp_path / "board").mkdir()
    (tmp_path / "board" / "tune300").write_text("not a directory")  # the first stage cannot write there
    done = subprocess.run([*TOOL, "--out", "board", "--no-sb3", "--tasks", "lqr", "--methods", "npg-w", "--budgets",
                           "300,500", "--doc", "LB.md"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stderr
    assert f"--out {tmp_path / 'board' / 'tune300'}" in done.stderr and "lane 1 stopped at tune300" in done.stderr
    assert not (tmp_path / "LB.md").exists() and not (ROOT / "board").exists()


@pytest.mark.parametrize("args, named", [
    (["--runs", "0"], "--runs"), (["--runs", "5", "--split-runs", "5"], "--split-runs"),
    (["--tasks", "mars"], "mars"), (["--budgets", "300,x"], "--budgets"), (["--budgets", "300,300"], "--budgets"),
    (["--budgets", "300,500", "--sac-budgets", "500"], "--sac-budgets"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, named):
    done = _run("--out", str(tmp_path / "board"), "--no-sb3", *args)
    assert done.returncode == 2 and named in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "board").exists()


@pytest.mark.heavy
def test_a_tiny_board_runs_end_to_end(tmp_path):
    board, doc = tmp_path / "board", tmp_path / "LEADERBOARD.md"
    args = ["--out", str(board), "--no-sb3", "--tasks", "lqr", "--methods", "npg-w", "--budgets", "300,500",
            "--runs", "2", "--split-runs", "3", "--num-cpus", "1", "--doc", str(doc)]
    done = _run(*args)
    assert done.returncode == 0, done.stderr[-2000:]
    first = json.loads((board / "tune300" / "hparams.json").read_text())["tasks"]["lqr"]["npg-w"]
    second = json.loads((board / "tune500" / "hparams.json").read_text())["tasks"]["lqr"]["npg-w"]
    # the later budget: the step around the first's choice, the exploration held at it
    assert second["hparams"]["init_std"] == first["hparams"]["init_std"] and second["axes"]["init_std"] == "held"
    for budget, entry in ((300, first), (500, second)):
        spec = json.loads((board / f"bench{budget}" / "bench.json").read_text())
        assert spec["hparams"]["lqr"]["npg-w"] == entry["hparams"] and spec["split_runs"] == 3
    text = doc.read_text()
    assert "### Budget 300, final score" in text and "### Budget 500, final score" in text
    again = _run(*args)
    listed = {line.split(":", 1)[0]: line for line in text.splitlines() if line.startswith("Hyper-parameters at ")}
    for budget, entry in ((300, first), (500, second)):  # each budget's own table
        assert f"lqr/npg-w: {json.dumps(entry['hparams'], sort_keys=True)}" in listed[f"Hyper-parameters at {budget} steps"]
    # resuming is each stage's own (tests/experiments/test_bench.py: a second invocation reruns nothing)
    times = _run(*args, "--times")  # each stage's cells and their summed wall and CPU seconds
    assert times.returncode == 0, times.stderr[-2000:]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in times.stdout.splitlines()[2:]}
    assert list(rows) == ["tune300", "tune500", "bench300", "bench500"]
    for stage, row in rows.items():
        results = [json.loads(p.read_text()) for p in (board / stage / "cells").glob("*/result.json")]
        assert int(row[1]) == len(results) > 0
        assert row[3] == f"{sum(r['train_cpu_seconds'] for r in results):.0f} ({len(results)})"


@pytest.mark.heavy
def test_an_interrupt_stops_the_running_stage_and_leaves_no_process_behind(tmp_path):
    import signal
    import time

    board = tmp_path / "board"
    # started as a background job of a script is: SIGINT ignored, which its stages would inherit
    process = subprocess.Popen([*TOOL, "--out", str(board), "--no-sb3", "--tasks", "lqr", "--methods", "npg-w",
                                "--budgets", "20000,30000", "--num-cpus", "1", "--doc", str(tmp_path / "LB.md")],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.time() + 120
    while not (board / "tune20000" / "cells").exists() and time.time() < deadline:  # the first stage is running
        time.sleep(0.5)
    time.sleep(3)
    process.send_signal(signal.SIGTERM)
    started = time.time()
    _, err = process.communicate(timeout=200)
    assert time.time() - started < 100, "the stage was killed at _stop's timeout, not stopped by its signal"
    assert process.returncode == 130, err[-2000:]
    assert "interrupted; the finished cells are kept" in err
    left = subprocess.run(["pgrep", "-f", str(board)], capture_output=True, text=True)
    assert left.stdout.strip() == "", left.stdout  # the stage's process (and its Ray) stopped with it
