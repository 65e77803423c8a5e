"""tools/frozen_falls.py on real crawler runs: its copies are the trial's own trajectory, the held θ is the
trial's θ at that step (checked against the library's own run to that step), and a held θ stays held."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import crawler_falls  # noqa: E402
import frozen_falls  # noqa: E402

from npgpe.training import Plan, RunConfig, train, train_steps  # noqa: E402


@pytest.fixture(scope="module")
def measurement(tmp_path_factory):
    """A crawler_falls measurement of 2 trials × 1 200 steps, its summary told that trial 1 fell at 800."""
    out = tmp_path_factory.mktemp("falls") / "m"
    assert crawler_falls.main(["--learner", "npg-u", "--trials", "2", "--steps", "1200", "--seed", "3", "--window",
                               "100", "--part-size", "2", "--greedy-steps", "0", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    summary["falls"] = [{"trial": 1, "fall_window_end_step": 800}]
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def test_the_copies_repeat_the_trial_and_hold_its_theta_of_that_step(measurement):
    result = frozen_falls.frozen_falls(measurement, 1, n_copies=2, hold=300)
    assert result["copies_equal_the_measured_run_before_start"] is True
    assert result["start"] == 500 and [e["held"] for e in result["thetas"]] == [f"theta({m})" for m in (500, 600, 700, 800)]
    assert all(np.shape(e["window_reward"]) == (2, 3) for e in result["thetas"])
    # θ after 500 steps, from the library's ordinary run of 500 steps (another path): its w part
    run = train(RunConfig(task="crawler", learner="npg-u", steps=500, trials=2, seed=3, window=100, workers=1,
                          greedy_steps=0))
    n = len(run["final_mean_params"][1])
    assert np.array_equal(np.array(result["thetas"][0]["theta"][:n]), np.asarray(run["final_mean_params"][1]))
    assert not np.array_equal(result["thetas"][0]["theta"], result["thetas"][3]["theta"])


@pytest.mark.parametrize("learner", ["npg-u", "nac-u", "npg-w"])
def test_the_theta_that_acts_is_the_held_one_and_each_copy_draws_its_own_noise(learner):
    """Spied at each draw (NAC(u) updates θ inside act, before its draw; NPG(w) draws w̃ from θ): from
    the start on every action comes from the held θ, also when its std lies below the learner's floor."""
    plan = Plan.resolve(RunConfig(task="crawler", learner=learner, steps=400, trials=3, seed=5, window=100,
                                  workers=1, greedy_steps=0, hparams={"check_interval": 3, "max_steps_between_updates": 7}
                                  if learner == "nac-u" else {}))
    chunk = frozen_falls.copies(plan, 2, 3)
    held = np.repeat(chunk.learner.theta[:1] + 0.25, 3, axis=0)
    held[:, chunk.learner._diagonal_of_factor()[0]] = 1e-4  # below min_std = 1e-3
    draw = "draw" if learner == "npg-w" else "_sample"
    original, seen = getattr(chunk.learner, draw), []

    def spy(*args, **kwargs):
        seen.append(chunk.learner.theta.copy())
        return original(*args, **kwargs)

    setattr(chunk.learner, draw, spy)
    noise = [None] + [np.random.default_rng(seed) for seed in (1, 2)]
    train_steps(chunk, 0, [frozen_falls.Freeze(200, held, noise)])
    assert len(seen) == 400 and not np.array_equal(seen[199], held)
    assert all(np.array_equal(theta, held) for theta in seen[200:]), learner
    before, after = chunk.curve.reward[:, :2], chunk.curve.reward[:, 2:]
    assert np.array_equal(before[0], before[1]) and np.array_equal(before[0], before[2])  # one trajectory
    assert not np.array_equal(after[0], after[1]) and not np.array_equal(after[1], after[2])


@pytest.mark.parametrize("args, says", [
    (["--trial", "0"], "trial 0 did not fall"),
    (["--trial", "1", "--copies", "0"], "--copies"),
    (["--trial", "1", "--quiet", "-1"], "--quiet"),
    (["--trial", "1", "--hold", "150"], "multiple of the measurement's window"),
])
def test_bad_input_is_one_line_and_exit_2(measurement, tmp_path, args, says):
    out = tmp_path / "frozen.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "frozen_falls.py"), str(measurement), *args,
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and says in done.stderr, done.stderr
    assert not out.exists()


def test_a_missing_measurement_is_one_line_and_exit_2(tmp_path):
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "frozen_falls.py"), str(tmp_path / "nope"),
                           "--trial", "1", "--out", str(tmp_path / "f.json")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "nope" in done.stderr, done.stderr


def test_mix_swaps_the_controller_and_the_exploration_halves():
    n = 6  # the crawler's w
    recorded = {5: np.arange(9.0)[None], 7: -np.arange(9.0)[None]}
    held = dict(frozen_falls.held_thetas(recorded, [5, 7], n, mix=True))
    assert list(held) == ["theta(5)", "theta(7)", "w(5) D(7)", "w(7) D(5)"]
    assert held["w(5) D(7)"].tolist() == [[0, 1, 2, 3, 4, 5, -6, -7, -8]]
    assert held["w(7) D(5)"].tolist() == [[0, -1, -2, -3, -4, -5, 6, 7, 8]]


def test_quiet_holds_w_with_the_exploration_all_but_off():
    recorded = {5: np.arange(9.0)[None] + 1.0}
    held = dict(frozen_falls.held_thetas(recorded, [5], 6, mix=False, quiet=1e-4, diagonal=np.array([6, 8])))
    assert held["w(5) D=0.0001"].tolist() == [[1, 2, 3, 4, 5, 6, 1e-4, 0, 1e-4]]


def test_a_quiet_copy_runs(measurement):
    result = frozen_falls.frozen_falls(measurement, 1, n_copies=1, hold=200, quiet=1e-4)
    quiet = [e for e in result["thetas"] if "D=" in e["held"]]
    assert len(quiet) == 4 and all(np.all(np.isfinite(e["window_reward"])) for e in quiet)
