"""Smoke tests of tools/bench_natural_gradient.py, tools/bench_npgw_step.py, tools/fig2_lqr.py, tools/noise_reward_growth.py, tools/lqr_methods.py,
tools/nes_crosscheck.py, tools/leaderboard_pilot.py, tools/fig4_crawler.py, tools/crawler_optimum.py and
tools/ars_summary.py at tiny sizes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> None:
    # 300 s: a few seconds of CPU each, but a starved machine (the heavy tier beside training runs) took
    # over 60 s of wall time for two of them; the limit is there to turn a hang into a failure
    subprocess.run([sys.executable, str(ROOT / "tools" / script), *args], cwd=ROOT, check=True,
                   capture_output=True, text=True, timeout=300)


@pytest.mark.heavy
def test_bench_natural_gradient_tiny(tmp_path):
    out_json, out_png = tmp_path / "cost.json", tmp_path / "cost.png"
    _run("bench_natural_gradient.py", "--sizes", "2", "3", "--batch", "3", "--repeats", "3", "--min-time", "0.001",
         "--budget", "0.05", "--fit-from", "2", "--eq5-extra", "5", "--out-json", str(out_json), "--out-png", str(out_png))
    result = json.loads(out_json.read_text())
    assert [r["n"] for r in result["rows"]] == [2, 3] and [r["d"] for r in result["rows"]] == [5, 9]
    for row in result["rows"]:
        assert row["single"]["eq3_library_vs_direct_rel_diff"] < 1e-8
        assert all(row[label][name]["median_s"] > 0 for label in ("single", "batched")
                   for name in ("eq5", "vanilla", "eq3", "eq3_update", "eq3_solve"))
    assert set(result["slopes_log_t_vs_log_n"]["single"]) >= {"eq5", "eq3"}
    assert out_png.stat().st_size > 0


@pytest.mark.heavy
def test_fig2_lqr_tiny(tmp_path):
    out_json = tmp_path / "fig2.json"
    _run("fig2_lqr.py", "--trials", "3", "--steps", "100", "--workers", "1", "--out-json", str(out_json),
         "--out-dir", str(tmp_path))
    result = json.loads(out_json.read_text())
    assert set(result["methods"]) == {"npg-w", "npg-u", "vpg-w", "vpg-u"}
    from npgpe import default_hparams

    for name, m in result["methods"].items():
        assert m["final_average_reward"]["n"] == 3
        assert m["hparams"]["alpha"] == default_hparams(name, "lqr")["alpha"]
        # from w₀ = 0 every learner's gain moves towards w* < 0 within 100 steps, none past −1
        assert -1.0 < m["final_gain"]["mean"] < 0.0, name
    for claim in result["claims"]:  # each verdict is the sign of the paired per-trial difference
        per_trial = {k: np.array(result["methods"][claim[k]]["per_trial"]["final_average_reward"])
                     for k in ("better", "worse")}
        diff = claim["final_average_reward"]
        assert diff["mean"] == pytest.approx(np.mean(per_trial["better"] - per_trial["worse"]), abs=1e-5)
        assert diff["holds"] == (diff["mean"] > 0)
    assert (tmp_path / "fig2_lqr.png").stat().st_size > 0 and (tmp_path / "fig2_lqr_gain.png").stat().st_size > 0


def test_noise_reward_growth_tiny(tmp_path):
    out_json = tmp_path / "growth.json"
    _run("noise_reward_growth.py", "--trials", "2", "--steps", "50", "--out", str(out_json))
    result = json.loads(out_json.read_text())
    assert [(r["agent"], r["hparams"]["baseline"], r["hparams"]["exploration_step"]) for r in result["rows"][:3]] == [
        ("npg-w", "average", 1.0), ("npg-w", "average", 0.3), ("npg-w", "average", 0.1)]
    assert {r["hparams"]["baseline"] for r in result["rows"]} == {"average", "optimal", "optimal-per-parameter"}
    for row in result["rows"]:
        assert len(row["std_growth_per_trial"]) == 2 and row["std_growth_mean_over_trials"] > 0
        assert row["std_growth_max_over_trials"] == max(row["std_growth_per_trial"])


def test_lqr_methods_tiny(tmp_path):
    out_json = tmp_path / "lqr_methods.json"
    _run("lqr_methods.py", "--seeds", "1", "--trials", "2", "--steps", "400", "--agents", "ars,xnes",
         "--out", str(out_json))
    result = json.loads(out_json.read_text())
    assert [r["agent"] for r in result["rows"]] == ["ars", "xnes"] and result["seeds"] == [100]
    for row in result["rows"]:
        assert row["final_gain"]["n"] == 1 and row["hparams"]["horizon"] == 100
        assert 0.0 <= row["fraction_within_5_percent"] <= 1.0


def test_nes_crosscheck_agrees_with_pypop7_in_one_step_tiny(tmp_path):
    """Runs where pypop7 is installed (see the tool's docstring); skipped elsewhere."""
    pytest.importorskip("pypop7.optimizers.nes.xnes", reason="pypop7 is installed apart for this cross-check")
    out_json = tmp_path / "nes.json"
    _run("nes_crosscheck.py", "--cases", "sphere:3:300", "--seeds", "1", "--out", str(out_json))
    rows = {r["method"]: r for r in json.loads(out_json.read_text())["rows"]}
    assert set(rows) == {"snes", "xnes"}
    for method, bound in (("snes", 1e-12), ("xnes", 1e-8)):
        row = rows[method]
        assert (row["function"], row["n"], row["budget"]) == ("sphere", 3, 300)
        assert row["generations"] > 10
        assert row["one_step_mean_difference_per_scale"] < bound and row["one_step_relative_factor_difference"] < bound


def test_crawler_plateau_tiny(tmp_path):
    out_json = tmp_path / "plateau.json"
    _run("crawler_plateau.py", "--samples", "3", "--steps", "5", "--sigmas", "0,1", "--out", str(out_json))
    rows = json.loads(out_json.read_text())["rows"]
    assert [r["sigma"] for r in rows] == [0.0, 1.0]
    assert abs(rows[0]["max"]) < 1e-9 and rows[0]["above_0.001"] == 0.0  # w = 0 holds the arm still


@pytest.mark.heavy
def test_leaderboard_pilot_tiny(tmp_path):
    out_json = tmp_path / "pilot.json"
    _run("leaderboard_pilot.py", "--methods", "snes", "fd", "--spreads", "0.2", "2", "--trials", "1", "--steps", "400",
         "--processes", "1", "--out", str(out_json), "--sweep-dir", str(tmp_path / "cells"))
    result = json.loads(out_json.read_text())
    fd = [p["hparams"] for p in result["results"]["fd"]]  # generic perturbation std 0.2: s = 1 and 10
    assert [p["perturbation_std"] for p in fd] == pytest.approx([0.2, 2.0])
    assert fd[1]["step_size"] == pytest.approx(100 * fd[0]["step_size"])  # g_FD ∝ 1/s: α goes with s²
    assert [p["hparams"]["init_std"] for p in result["results"]["snes"]] == pytest.approx([0.2, 2.0])
    for method, points in result["results"].items():
        best = max(points, key=lambda p: p["final_average_reward"])
        assert result["chosen"][method] == {"scale": best["scale"], "spread": best["spread"],
                                            "hparams": best["hparams"]}


@pytest.mark.heavy
def test_fig4_crawler_tiny_reports_the_paired_gain_of_the_longer_run(tmp_path):
    """The horizon rows of tools/fig4_crawler.py: each trial's whole-run final minus its first-H final, whose
    mean must equal the difference of the two reported means (computed separately from the curves)."""
    out_json, raw = tmp_path / "fig4.json", tmp_path / "raw.npz"
    _run("fig4_crawler.py", "--trials", "3", "--steps", "400", "--workers", "1", "--horizons", "200",
         "--out-json", str(out_json), "--out-dir", str(tmp_path), "--save-npz", str(raw))
    result = json.loads(out_json.read_text())
    with np.load(raw) as curves:
        for agent, rows in result["horizons"].items():
            row = rows["200"]
            windows = curves[f"{agent}/window_reward"]  # 100 windows of 4 steps
            full, short = windows[:, 90:].mean(axis=1), windows[:, 45:50].mean(axis=1)
            assert row["final_average_reward"]["mean"] == pytest.approx(short.mean(), rel=1e-12)
            assert row["gain_to_full_run"]["mean"] == pytest.approx(
                result["methods"][agent]["final_average_reward"]["mean"] - row["final_average_reward"]["mean"],
                rel=1e-9, abs=1e-15)
            assert row["trials_losing_to_full_run"] == int((full < short).sum())


@pytest.mark.heavy
def test_crawler_optimum_tiny_on_crawler3_scores_its_controller_as_the_dm_control_env_does(tmp_path,
                                                                                           perceptron_rewards):
    """The three-link task's optimum search: 12 weights, and the reported reward is the one the
    dm_control environment gives that controller, stepped here by hand (u = σ(W [o, 1]))."""
    out_json = tmp_path / "o3.json"
    _run("crawler_optimum.py", "--task", "crawler3", "--max-evals", "24", "--evals-per-restart", "12", "--popsize",
         "6", "--steps", "30", "--transient", "5", "--verify-steps", "40", "--out-json", str(out_json))
    result = json.loads(out_json.read_text())
    assert result["task"] == "crawler3" and len(result["best_params"]) == 12
    assert result["best_params_layout"].count("w_3,") == 4 and result["evaluations_used"] >= 24
    from tasks import crawler3

    rewards = perceptron_rewards(crawler3.forward(), np.asarray(result["best_params"]).reshape(3, 4), 5 + 40)
    assert result["best_average_reward"] == pytest.approx(np.mean(rewards[5:]), rel=1e-9, abs=1e-12)
    assert result["verification"]["average_reward_from_step_0"] == pytest.approx(np.mean(rewards[:40]), rel=1e-9,
                                                                                  abs=1e-12)
    # the search's own objective: the same controller over steps [transient, transient + steps)
    assert result["objective_average_reward"] == pytest.approx(np.mean(rewards[5:35]), rel=1e-9, abs=1e-12)


@pytest.mark.heavy
def test_bench_cost_ladder_tiny(tmp_path):
    """Two rungs, two learners, K = 1 and 2: a physics row and a learner row per cell, a cell over its
    memory bound reported as skipped, a slope fitted over the rungs, the plot written, resumable."""
    out_json, out_png = tmp_path / "ladder.json", tmp_path / "ladder.png"
    args = ["--tasks", "crawler,crawler3", "--learners", "npg-w,ars", "--trials", "1,2", "--min-time", "0.01",
            "--fit-from", "1", "--out-json", str(out_json), "--out-png", str(out_png)]
    _run("bench_cost_ladder.py", *args)
    result = json.loads(out_json.read_text())
    rows = result["rows"]
    assert len(rows) == 2 * 2 * 3
    physics = [r for r in rows if "physics_seconds_per_step" in r]
    assert sorted((r["task"], r["trials"]) for r in physics) == [("crawler", 1), ("crawler", 2), ("crawler3", 1),
                                                                ("crawler3", 2)]
    learners = [r for r in rows if r.get("learner")]
    assert all(r["learner_seconds_per_step"] > 0 and r["steps_timed"] >= 3 for r in learners)
    assert {r["n"] for r in learners} == {6, 12}
    npgw = next(r for r in learners if r["learner"] == "npg-w" and r["task"] == "crawler")
    assert npgw["state_bytes_per_trial"] >= 8 * (6 + 2 * 6 * 7 // 2)  # θ = (w, C packed) and its trace at least
    assert result["summary"]["npg-w K=1"]["fit"]["slope"] is not None
    assert result["summary"]["npg-w K=1"]["largest_rung_within_6h"] == 12  # both rungs: far below 21.6 ms
    ars = [r for r in learners if r["learner"] == "ars"]  # timed over whole generations of P·H steps
    assert all(r["steps_per_update"] > 1 and r["steps_timed"] % r["steps_per_update"] == 0 for r in ars)
    assert out_png.stat().st_size > 0
    model = tmp_path / "model.json"
    _run("bench_cost_ladder.py", *args, "--write-model", str(model))  # every cell there already: nothing re-measured
    assert json.loads(out_json.read_text())["rows"] == rows
    built = json.loads(model.read_text())  # the K = 1 rows, per learner, by n: apart if the kernels were there
    written = built["compiled"]["learners"] if npgw["compiled"] else built["learners"]
    assert [p["n"] for p in written["npg-w"]] == [6, 12]
    assert written["npg-w"][0]["seconds_per_step"] == npgw["learner_seconds_per_step"]
    tiny = tmp_path / "tiny.json"
    _run("bench_cost_ladder.py", "--tasks", "crawler", "--learners", "npg-w", "--trials", "1", "--min-time", "0.01",
         "--max-bytes", "8", "--out-json", str(tiny))
    assert "max-bytes" in json.loads(tiny.read_text())["rows"][1]["skipped"]
    bad = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_cost_ladder.py"), "--learners", "nope",
                          "--out-json", str(tmp_path / "x.json")], capture_output=True, text=True)
    assert bad.returncode == 2 and "nope" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.heavy
def test_ars_summary_pools_every_trial_of_every_run(tmp_path):
    import npgpe

    runs = []
    for seed, trials in ((1, 2), (2, 3)):
        out = tmp_path / f"run{seed}"
        npgpe.train({"task": "lqr", "learner": "ars", "steps": 400, "trials": trials, "seed": seed, "workers": 1,
                     "greedy_steps": 50}, out)
        runs.append(out)
    out_json = tmp_path / "summary.json"
    _run("ars_summary.py", *map(str, runs), "--description", "tiny", "--threshold=-1e9", "--out-json", str(out_json))
    table = json.loads(out_json.read_text())
    greedy = [g for run in runs for g in json.loads((run / "result.json").read_text())["greedy_average_reward_per_trial"]]
    assert len(greedy) == 5 and table["greedy_return_mean"] == pytest.approx(np.mean(greedy))
    assert table["greedy_return_se"] == pytest.approx(np.std(greedy, ddof=1) / np.sqrt(5))
    assert table["greedy_return_median"] == pytest.approx(np.median(greedy)) and table["seeds_above_-1e+09"] == 5
    assert [r["config"]["seed"] for r in table["runs"]] == [1, 2] and "--seed 2" in table["runs"][1]["command"]
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "ars_summary.py"), str(tmp_path / "missing"),
                           "--description", "x", "--out-json", str(tmp_path / "x.json")], capture_output=True, text=True)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.json").exists()


@pytest.mark.heavy
def test_bench_npgw_step_tiny_times_each_path_against_the_floor(tmp_path):
    from npgpe.algorithms import compiled

    out = tmp_path / "step.json"
    _run("bench_npgw_step.py", "--sizes", "8", "33", "--repeats", "2", "--calls", "2", "--out-json", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [r["n"] for r in rows] == [8, 33] and "compiled" not in rows[0]  # below COMPILED_FROM: numpy only
    assert ("compiled" in rows[1]) == compiled.available()
    for row in rows:
        for path in ("numpy", "compiled"):
            if path in row:
                assert row[path]["step_ms"] > 0 and len(row[path]["step_ms_all"]) == 2
                assert row[path]["step_over_floor"] == pytest.approx(row[path]["step_ms"] / row["floor_ms"])
