"""tools/crawler_falls.py: the library's run measured from inside, in resumable parts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import npgpe

ROOT = Path(__file__).resolve().parents[2]


def _falls(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "crawler_falls.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.heavy
@pytest.mark.parametrize("learner", ["npg-u", "npg-w"])
def test_parts_are_the_runs_trials_and_a_rerun_skips_them(tmp_path, learner):
    out = tmp_path / "falls"
    args = ["--learner", learner, "--trials", "3", "--steps", "400", "--window", "40", "--seed", "5",
            "--greedy-steps", "50", "--part-size", "2", "--out", str(out)]
    first = _falls(*args)
    assert first.returncode == 0, first.stderr
    assert [line.split(":")[0] for line in first.stdout.splitlines() if line.startswith("trials ")] == [
        "trials 0–1", "trials 2–2"]
    parts = [np.load(out / name) for name in ("part-0000.npz", "part-0002.npz")]
    reward = np.concatenate([p["window_reward"] for p in parts])
    run = npgpe.train({"task": "crawler", "learner": learner, "steps": 400, "trials": 3, "seed": 5, "window": 40,
                       "greedy_steps": 50})
    np.testing.assert_array_equal(reward, run["curves"]["window_reward"])  # same trials, bit for bit
    np.testing.assert_array_equal(np.concatenate([p["greedy_reward"] for p in parts]),
                                  run["greedy_average_reward_per_trial"])
    for p in parts:
        for name in ("kl_step_max", "kl_step_sum", "kl_window", "dw_sum", "dw_max"):
            assert np.all(p[name] >= 0) and np.all(np.isfinite(p[name]))
        assert np.all(p["kl_step_max"] <= p["kl_step_sum"] + 1e-15) and np.all(p["dw_max"] <= p["dw_sum"] + 1e-15)
        assert np.all(p["std_min"] <= p["std_max"]) and np.all(p["std_min"] > 0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trials_fallen"] + summary["trials_steady"] == 3
    again = _falls(*args)
    assert again.returncode == 0 and not any(line.startswith("trials ") for line in again.stdout.splitlines())
    assert json.loads((out / "summary.json").read_text()) == summary
    assert _falls("--out", str(out), "--summary-only").returncode == 0
    assert json.loads((out / "summary.json").read_text()) == summary
    table = _falls("--compare", str(out), str(out))
    assert table.returncode == 0 and "final 0.0000 ± 0.0000 (higher in 0 of 3 trials)" in table.stdout, table.stdout


@pytest.mark.heavy
def test_another_runs_parts_and_bad_input_are_one_line(tmp_path):
    out = tmp_path / "falls"
    assert _falls("--learner", "npg-u", "--trials", "1", "--steps", "40", "--window", "20", "--out", str(out)).returncode == 0
    for args, words in ((["--trials", "2"], "another run"), (["--set", "alpha"], "KEY=VALUE"),
                        (["--set", "alpha=-1"], "alpha"), (["--part-size", "0"], "part-size")):
        result = _falls("--learner", "npg-u", "--trials", "1", "--steps", "40", "--window", "20", "--out", str(out), *args)
        assert result.returncode == 2 and words in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr


@pytest.mark.heavy
def test_a_measurement_made_before_a_neutral_option_existed_resumes(tmp_path):
    """config.json written without NPG(u)'s trust region (its keys dropped, as before they existed): the same
    command with the region off (the default then) finds its parts; with the option set it is another run."""
    out = tmp_path / "falls"
    args = ["--learner", "npg-u", "--trials", "2", "--steps", "40", "--window", "20", "--part-size", "1",
            "--out", str(out), "--set", "trust_kl=0"]
    assert _falls(*args).returncode == 0
    config = json.loads((out / "config.json").read_text())
    for key in ("trust_kl", "trust_window"):
        del config["hparams"][key]
    (out / "config.json").write_text(json.dumps(config))
    (out / "part-0001.npz").unlink()
    again = _falls(*args)
    assert again.returncode == 0, again.stderr
    assert [line.split(":")[0] for line in again.stdout.splitlines() if line.startswith("trials ")] == ["trials 1–1"]
    bounded = _falls(*args, "--set", "trust_kl=0.5")
    assert bounded.returncode == 2 and "another run" in bounded.stderr
