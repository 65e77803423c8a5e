"""tools/horizon_study.py: the short-horizon numbers read from a long run equal those of a short run;
tools/learner_internals.py: its run is the library's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npgpe.training import RunConfig, train_all
from tasks.crawler import CONTROL_PERIOD

ROOT = Path(__file__).resolve().parents[2]


def _tool(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / script), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.heavy
def test_short_horizon_read_from_long_run_equals_a_short_run(tmp_path):
    """The study trains only the long run; its "at short" numbers must be what a short run reports."""
    out = tmp_path / "horizon.json"
    short, long = 400, 1000
    done = _tool("horizon_study.py", "--methods", "npg-u", "--trials", "2", "--seed", "5", "--short", str(short),
                 "--long", str(long), "--out", str(out))
    assert done.returncode == 0, done.stderr
    entry = json.loads(out.read_text())["runs"][0]
    separate = train_all(RunConfig(task="crawler", learner="npg-u", steps=short, trials=2, seed=5, workers=1,
                             greedy_steps=500))
    np.testing.assert_array_equal(entry["per_trial"]["at_short"], separate["final_average_reward"])
    assert entry["greedy_speed_short_m_per_s"]["mean"] == pytest.approx(
        float(np.mean(separate["greedy_average_reward"])) / CONTROL_PERIOD, rel=1e-12)
    # and the long run's own last 10 % is a different number: the comparison is not vacuous
    assert entry["per_trial"]["at_long"] != entry["per_trial"]["at_short"]


@pytest.mark.parametrize("args, message", [
    (["--short", "3000", "--long", "3100"], "multiple of"),
    (["--short", "25"], "multiple of"),
    (["--grid", "npg-w:alpha=-1"], "alpha"),
    (["--grid", "npg-w:alfa=1"], "alfa"),
    (["--set", "npg-w:alpha"], "METHOD:KEY=VALUE"),
    (["--methods", "npg-w", "--set", "nac-u:alpha=1"], "not among --methods"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    out = tmp_path / "horizon.json"
    out.write_text('{"runs": []}\n')
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "horizon_study.py"), *args, "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert out.read_text() == '{"runs": []}\n'


def _internals(tmp_path, agent: str, steps: int, window: int) -> dict:
    out = tmp_path / f"internals-{agent}.json"
    done = _tool("learner_internals.py", "--learner", agent, "--trials", "2", "--steps", str(steps), "--window",
                 str(window), "--seed", "3", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return json.loads(out.read_text())["runs"][0]


@pytest.mark.heavy
def test_learner_internals_follows_the_runner_and_counts_nac_updates(tmp_path):
    """Its run is the runner's (same curve and final average, bit for bit); NAC(u) moves θ at most once per
    two angle checks, the GPOMDP learners every step."""
    steps, window = 400, 40
    entry = _internals(tmp_path, "nac-u", steps, window)
    reference = train_all(RunConfig(task="crawler", learner="nac-u", steps=steps, trials=2, seed=3, workers=1,
                                    window=window, greedy_steps=0))
    np.testing.assert_array_equal(entry["per_window"]["reward"], reference["window_reward"].mean(axis=0))
    assert entry["final_average_reward"]["mean"] == float(np.mean(reference["final_average_reward"]))
    assert entry["diverged"] is None and entry["per_window"]["step"] == list(range(window, steps + 1, window))
    check_interval = 20  # nac-u's default: a new reference estimate, then a comparison, before each update
    updates = np.array(entry["per_window"]["updates"])
    assert updates.sum() > 0 and np.all(updates <= window // (2 * check_interval) + 1)
    gpomdp = _internals(tmp_path, "npg-u", steps, window)
    assert gpomdp["per_window"]["updates"][1:] == [float(window)] * (steps // window - 1)
