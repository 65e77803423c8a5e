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
    (["--runs", "3"], "--runs"),  # --agree's: refused by the speed check
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    out = tmp_path / "sac.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_sac.py"), *args, "--out-json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and says in done.stderr, done.stderr
    assert not out.exists()


@pytest.mark.parametrize("args, says", [
    (["--runs", "1"], "--runs"),
    (["--steps", "100"], "--steps"),
    (["--learning-rate", "nan"], "--learning-rate"),
    (["--learning-rate", "-1e-3"], "--learning-rate"),
    (["--task", "nope"], "nope"),
    (["--seed", "3"], "--seed"),  # read by the speed check only: refused, not ignored
    (["--warmup", "200", "--repeats", "2"], "--warmup, --repeats"),
])
def test_agree_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    out = tmp_path / "agree.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_sac.py"), "--agree", *args,
                           "--out-json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and says in done.stderr, done.stderr
    assert not out.exists()


def test_agreement_summary_is_welchs_t_and_the_median_rates():
    """Against scipy's unequal-variance t-test, an independent computation of the same statistic."""
    import numpy as np
    from scipy import stats

    sys.path.insert(0, str(ROOT / "tools"))
    import bench_sac

    rng = np.random.default_rng(5)
    runs = [{"implementation": i, "k": k, "final": float(rng.normal(0.05 if i == "sbx" else 0.04, 0.01)),
             "greedy": float(rng.normal(0.2, 0.05 if i == "sbx" else 0.01)),
             "steps_per_second": float(30 + 20 * (i == "sbx") + k)}
            for k in range(5) for i in ("sb3", "sbx")]
    summary = bench_sac.agreement_summary(runs)
    for key in ("final", "greedy"):
        a = [r[key] for r in runs if r["implementation"] == "sb3"]
        b = [r[key] for r in runs if r["implementation"] == "sbx"]
        assert summary[key]["welch_t_sbx_minus_sb3"] == pytest.approx(stats.ttest_ind(b, a, equal_var=False).statistic)
        assert summary[key]["sbx"]["se"] == pytest.approx(np.std(b, ddof=1) / np.sqrt(5))
    assert summary["median_steps_per_second"] == {"sb3": 32.0, "sbx": 52.0, "sbx_over_sb3": 52.0 / 32.0}


@pytest.mark.parametrize("content, says", [
    ("[]", "not an agreement check"),
    ('{"settings": {}, "runs": [{"k": 0}]}', "not an agreement check"),
    ("{oops", "not a JSON file"),
    ('{"settings": {"task": "crawler", "runs": 5, "steps": 20000, "learning_rate": 0.0003}, "runs": []}',
     "other settings"),
])
def test_agree_keeps_a_file_it_cannot_resume_and_says_so_in_one_line(tmp_path, content, says):
    out = tmp_path / "agree.json"
    out.write_text(content)
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_sac.py"), "--agree", "--runs", "3",
                           "--steps", "500", "--out-json", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and says in done.stderr, done.stderr
    assert out.read_text() == content
