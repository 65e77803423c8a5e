"""The infeasibility guard: a learner whose predicted time or memory makes its budget infeasible is
refused before anything is written, with the prediction; ``allow_infeasible`` runs it anyway."""

from __future__ import annotations

import subprocess
import sys

import pytest

import npgpe
from npgpe.training import Plan, RunConfig, feasibility

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # Ant's XML: settotalmass


def test_full_c_npgpe_on_ant_for_a_billion_steps_is_refused_in_one_line(tmp_path):
    """n = 8 × 105 = 840: C is 840² per trial and eq. (5) O(n²) per step. Measured 4 ms per step on
    these cores, so 10 M steps (11 h) sit at the 12 h limit and a faster machine would train them;
    10⁹ steps are about 1 000 h, refused on any machine within a factor 80 of these. The timeout turns
    a run that was not refused into a failure, not a hang."""
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-W", "ignore", "-m", "npgpe.cli", "train", "--task", "ant", "--learner",
                           "npg-w", "--steps", "1000000000", "--out", str(out)], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "infeasible" in done.stderr and "n = 840" in done.stderr and " h " in done.stderr
    assert "--allow-infeasible" in done.stderr and not out.exists()


def test_the_prediction_scales_with_steps_and_trials_and_counts_the_state():
    plan = Plan.resolve(RunConfig(task="ant", learner="npg-w", steps=1000, trials=4, workers=1))
    prediction = feasibility.predict(plan)
    n = plan.controller.n_params
    assert prediction.bytes_per_trial >= 8 * n * n  # C alone
    assert prediction.bytes == 4 * prediction.bytes_per_trial
    assert prediction.seconds == pytest.approx(prediction.seconds_per_step * 1000 * 4)


def test_small_controllers_are_not_probed_and_allow_infeasible_runs_anyway(tmp_path, monkeypatch):
    assert feasibility.check(Plan.resolve(RunConfig(task="hopper", learner="npg-u", steps=10**9))) is None
    monkeypatch.setattr(feasibility, "PROBE_FROM", 0)
    monkeypatch.setattr(feasibility, "MAX_SECONDS", 1e-9)
    config = {"task": "hopper", "learner": "npg-w", "steps": 50, "trials": 1, "greedy_steps": 0}
    with pytest.raises(ValueError, match="infeasible"):
        npgpe.train(config, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    assert npgpe.train(config, tmp_path / "allowed", allow_infeasible=True)["steps"] == 50
