"""``npgpe bench``: a tiny leaderboard (the LQR, NPG(w) and NPG(u), 500 steps, 4 runs each) end to end
on a local Ray, resumed without rerunning a cell, and its report read back: the tables' numbers
against independent computations (scipy's trimmed mean and Mann–Whitney U), the figures written,
the document's other text kept; bad input is one line and exit 2."""

from __future__ import annotations

import csv
import json
import logging
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from npgpe.experiments import bench, leaderboard, scoring, sweep
from npgpe.training import train
from npgpe.cli import main
from test_cli import assert_refused
from npgpe.training import RunConfig

ray = pytest.importorskip("ray")
pytest.importorskip("rliable")
ROOT = Path(__file__).resolve().parents[2]
ARGV = ["bench", "--tasks", "lqr", "--methods", "npg-w,npg-u", "--budget", "500", "--seeds", "4", "--quiet"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def local_ray():
    ray.init(address="local", num_cpus=1, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False,
             job_config=ray.job_config.JobConfig(code_search_path=[str(ROOT)]))
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def bench_dir(local_ray, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "lqr"
    assert main([*ARGV, "--out", str(out)]) == 0
    return out


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.heavy
def test_cells_are_train_runs_on_the_held_out_seed(bench_dir, tmp_path):
    rows = _rows(bench_dir)
    assert [(r["learner"], r["status"], r["trials"], r["seed"]) for r in rows] == \
        [("npg-w", "done", "4", str(bench.HELD_OUT_SEED)), ("npg-u", "done", "4", str(bench.HELD_OUT_SEED))]
    for row in rows:
        result = json.loads((bench_dir / row["run_dir"] / "result.json").read_text())
        assert result["greedy_steps"] == bench.GREEDY_STEPS
        tuned = bench.load_hparams()["lqr"][row["learner"]]  # the table the bench reads by default
        assert result["hparams"] | tuned == result["hparams"]
        alone = train(RunConfig(task="lqr", learner=row["learner"], steps=500, trials=4, seed=bench.HELD_OUT_SEED,
                                hparams=tuned, greedy_steps=bench.GREEDY_STEPS), tmp_path / row["learner"])
        assert result["final_average_reward_per_trial"] == list(alone["final_average_reward_per_trial"])
        assert result["greedy_average_reward_per_trial"] == list(alone["greedy_average_reward_per_trial"])
        assert len(set(result["final_average_reward_per_trial"])) == 4  # four distinct runs


def test_a_second_invocation_reruns_nothing(bench_dir):
    before = {p: p.stat().st_mtime_ns for p in bench_dir.glob("cells/*/result.json")}
    report = bench.run_bench("lqr", "npg-w,npg-u", "500", 4, bench_dir)
    assert report["ran"] == [] and report["reused"] == 2
    assert {p: p.stat().st_mtime_ns for p in bench_dir.glob("cells/*/result.json")} == before
    invocations = json.loads((bench_dir / bench.BENCH_FILE).read_text())["invocations"]
    assert [i["cells_ran"] for i in invocations] == [2, 0]


def _table_row(text: str, heading: str, method: str) -> list[str]:
    section = text.split(heading, 1)[1]
    line = next(line for line in section.splitlines() if line.startswith(f"| {method} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


def _value_and_ci(cell: str) -> tuple[float, float, float]:
    value, low, high = map(float, re.match(r"(\S+) \[(\S+), (\S+)\]", cell).groups())
    return value, low, high


@pytest.mark.heavy
def test_report_tables_figures_and_kept_text(bench_dir, tmp_path):
    doc = tmp_path / "docs" / "LEADERBOARD.md"
    doc.parent.mkdir()
    doc.write_text("# Leaderboard\n\n## Protocol\n\nWritten by hand.\n")
    argv = ["bench", "--report", str(bench_dir), "--doc", str(doc), "--reps", "200"]
    assert main(argv) == 0
    text = doc.read_text()
    assert text.startswith("# Leaderboard\n\n## Protocol\n\nWritten by hand.\n")
    figures = sorted((doc.parent / "figures" / "leaderboard").glob("*.png"))
    assert [p.name for p in figures] == ["compute_lqr_500.png", "curves_lqr_500.png", "improvement_final_500.png",
                                         "improvement_greedy_500.png", "profile_final_500.png",
                                         "profile_greedy_500.png"]
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in figures)
    assert all(f"(figures/leaderboard/{p.name})" in text for p in figures)

    low, optimum = (float(v) for v in _table_row(text, "| task |", "lqr")[1:])
    assert optimum == pytest.approx(-0.404773, abs=1e-5)  # tasks/lqr.py's EMPIRICAL_OPTIMUM, printed to 5 digits
    scores = {}
    for row in _rows(bench_dir):
        result = json.loads((bench_dir / row["run_dir"] / "result.json").read_text())
        scores[row["learner"]] = {s: (np.array(result[f"{s}_average_reward_per_trial"]) - low) / (optimum - low)
                                for s in bench.SCORES}
    for score in bench.SCORES:
        heading = f"### Budget 500, {score} score"
        for method in ("npg-w", "npg-u"):
            cells = _table_row(text, heading, method)
            x = scores[method][score]
            iqm, iqm_low, iqm_high = _value_and_ci(cells[2])
            mean, mean_low, mean_high = _value_and_ci(cells[3])
            assert iqm == pytest.approx(stats.trim_mean(x, 0.25), abs=2e-3)  # printed to 3 decimals, low to 5 digits
            assert mean == pytest.approx(np.mean(x), abs=2e-3)
            assert iqm_low <= iqm <= iqm_high and mean_low <= mean <= mean_high
            assert int(cells[6]) == int(np.sum(x < 0.05))  # stuck: below 5 % of the way to the reference
        p, p_low, p_high = _value_and_ci(_table_row(text, heading, "npg-u")[4])
        u = stats.mannwhitneyu(scores["npg-w"][score], scores["npg-u"][score]).statistic
        assert p == pytest.approx(u / 16, abs=1e-3)  # P(X > Y) + ½ P(X = Y), Mann–Whitney's U / (N M)
        assert p_low <= p <= p_high

    # equal compute: each method's CPU milliseconds per agent step, as its run measured them
    compute = _table_row(text, "### At equal compute", "lqr, 500")
    header = next(line for line in text.split("### At equal compute")[1].splitlines() if line.startswith("| task"))
    for method, cell in zip([c.strip() for c in header.strip("|").split("|")][1:], compute[1:]):
        row = next(r for r in _rows(bench_dir) if r["learner"] == method)
        per_step = json.loads((bench_dir / row["run_dir"] / "result.json").read_text())["cpu_seconds_per_trial_step"]
        assert float(cell) == pytest.approx(per_step * 1e3, rel=5e-3), method

    assert main(argv) == 0  # a rerun replaces the section, bit for bit the same (the bootstrap is seeded)
    assert doc.read_text() == text and text.count(leaderboard.BEGIN) == 1


def test_tuning_grid_is_nine_points_around_the_registered_defaults():
    from npgpe.training import default_hparams

    for task in ("lqr", "crawler"):
        for method in bench.all_methods():
            grid = bench.tuning_grid(method, task)
            defaults = default_hparams(method, task)
            assert len(grid) == 9 and len({json.dumps(p, sort_keys=True) for p in grid}) == 9, (task, method)
            assert all(p.keys() == grid[0].keys() for p in grid)
            centre = grid[4]  # the middle point of the 3 × 3 grid is the default
            assert all(centre[k] == pytest.approx(defaults[k], rel=1e-3) for k in centre), (task, method, centre)
            step = "alpha" if "alpha" in centre else bench.TUNED_STEP[method]
            assert sorted(p[step] / defaults[step] for p in grid)[::3] == \
                pytest.approx([10 ** -0.5, 1, 10 ** 0.5], rel=1e-3)
            other = ({p["horizon"] for p in grid} if "horizon" in centre
                     else {round(p["init_std"] / defaults["init_std"], 3) for p in grid})
            assert other == ({50, 100, 200} if "horizon" in centre else {0.5, 1.0, 2.0})


def _tuning_row(task, agent, final, hparams, status="done", diverged=False):
    return {"task": task, "learner": agent, "status": status, "diverged": diverged, "final_average_reward": final,
            "hparams": json.dumps({**hparams, "beta": 0.9})}


def test_the_choice_is_the_best_finite_point_and_never_a_diverged_one(tmp_path):
    grid = bench.tuning_grid("npg-w", "lqr")
    rows = [_tuning_row("lqr", "npg-w", -1.0 - i, p) for i, p in enumerate(grid)]
    rows[5]["final_average_reward"], rows[5]["diverged"] = 5.0, True  # the best number, from a diverged run
    rows[7]["final_average_reward"] = -0.5  # the best finite, undiverged point
    rows[2]["status"], rows[2]["final_average_reward"] = "failed", float("nan")
    episodic = [_tuning_row("lqr", "ars", float("nan"), p, diverged=True) for p in bench.tuning_grid("ars", "lqr")]
    table = bench.choose(rows + episodic, budget=500, trials=2)
    entry = table["tasks"]["lqr"]["npg-w"]
    assert entry["hparams"] == grid[7] and entry["tuning_final_average_reward"] == -0.5  # "beta" left out
    assert len(entry["grid"]) == 9 and entry["grid"][json.dumps(grid[2], sort_keys=True)] is None
    ars = bench.tuning_grid("ars", "lqr")
    # nothing eligible, every point diverged: the one that ran longest (here none says: the first)
    assert table["tasks"]["lqr"]["ars"]["hparams"] == ars[0] and table["tasks"]["lqr"]["ars"]["all_diverged"]
    assert "diverged" in table["tasks"]["lqr"]["ars"]["source"]
    (tmp_path / "table.json").write_text(json.dumps(table))
    assert bench.load_hparams(tmp_path / "table.json") == {"lqr": {"npg-w": grid[7], "ars": ars[0]}}


def test_when_every_point_diverged_the_choice_is_the_one_that_ran_longest_and_its_edge_extends(tmp_path):
    """Every tuning point diverged (VPG(w) on Hopper, say): the entry is the point whose run lasted longest
    (its curve's finite windows, then the step its stop names), marked all_diverged, and the extension
    rule reads its axes as it reads a best point's, so the rounds look beyond it; failed cells alone
    leave the registered defaults."""
    grid = bench.tuning_grid("npg-w", "lqr")
    rows = []
    for i, point in enumerate(grid):
        cell = tmp_path / "cells" / f"c{i}"
        cell.mkdir(parents=True)
        windows = np.full((2, 10), np.nan)
        windows[:, :3 if i == 4 else 1] = 0.5  # point 4's runs lasted three windows, the others one
        np.savez(cell / "curves.npz", window_reward=windows)
        step = 100 + i  # among the one-window points, the later stop ranks higher
        (cell / "result.json").write_text(json.dumps({"stop_reason": f"npg-w: trace of trial 1 is not finite "
                                                                     f"after step {step}", "invalid_physics": None}))
        rows.append({**_tuning_row("lqr", "npg-w", float("nan"), point, diverged=True), "run_dir": f"cells/c{i}"})
    entry = bench.choose(rows, budget=500, trials=2, out=tmp_path, rounds_left=True)["tasks"]["lqr"]["npg-w"]
    assert entry["hparams"] == grid[4] and entry["all_diverged"] and "104 steps" in entry["source"]
    for row in rows:
        row["final_average_reward"] = float("nan")
    (tmp_path / "cells" / "c4" / "curves.npz").unlink()  # without its curve, the latest stop: point 8
    entry = bench.choose(rows, budget=500, trials=2, out=tmp_path, rounds_left=True)["tasks"]["lqr"]["npg-w"]
    assert entry["hparams"] == grid[8]
    assert set(entry["axes"].values()) <= {"interior", "edge", "edge: bound"} and "edge" in entry["axes"].values()
    failed = [_tuning_row("lqr", "npg-w", float("nan"), p, status="failed") for p in grid]
    assert bench.choose(failed, budget=500, trials=2)["tasks"]["lqr"]["npg-w"]["hparams"] == {}


@pytest.mark.heavy
def test_tune_writes_the_table_the_bench_reads(local_ray, tmp_path, capsys):
    out = tmp_path / "tune"
    argv = ["bench", "--tune", "--tasks", "lqr", "--methods", "npg-w", "--budget", "300", "--seeds", "2",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    rows = _rows(out)
    assert {r["seed"] for r in rows} == {str(bench.TUNING_SEED)}
    grid = bench.tuning_grid("npg-w", "lqr")

    def point(row):
        return {"alpha": float(row["alpha"]), "init_std": float(row["init_std"])}

    def lower_quartile(row):  # by hand: with 2 trials the 25 % point lies a quarter of the way up
        low, high = sorted(json.loads((out / row["run_dir"] / "result.json").read_text())
                           ["final_average_reward_per_trial"])
        return low + 0.25 * (high - low)

    initial = [r for r in rows if point(r) in grid]
    assert len(initial) == 9
    first = point(max(initial, key=lower_quartile))
    added = [point(r) for r in rows if point(r) not in grid]
    # the first extension round: the neighbours of the initial best that the grid lacked, nothing else
    neighbours = [{**first, "alpha": float(f"{first['alpha'] * f:.4g}")} for f in (10 ** -0.5, 10 ** 0.5)] + \
                 [{**first, "init_std": float(f"{first['init_std'] * f:.4g}")} for f in (0.5, 2.0)]
    missing = [p for p in neighbours if p not in grid]
    assert missing and all(p in added for p in missing) and len(added) <= 4 * bench.tuning.ROUNDS
    best = max(rows, key=lower_quartile)
    table = json.loads((out / bench.TUNE_FILE).read_text())
    entry = table["tasks"]["lqr"]["npg-w"]
    chosen = entry["hparams"]
    assert chosen == point(best)
    assert entry["tuning_final_lower_quartile"] == pytest.approx(lower_quartile(best), rel=1e-12)
    assert set(entry["axes"]) == {"alpha", "init_std"}
    assert all(v in ("interior", "edge: bound", "edge: rounds") for v in entry["axes"].values())
    assert str(out / bench.TUNE_FILE) in capsys.readouterr().err
    assert bench.load_hparams(out / bench.TUNE_FILE) == {"lqr": {"npg-w": chosen}}
    before = {p: p.stat().st_mtime_ns for p in out.glob("cells/*/result.json")}
    assert main(argv) == 0 and {p: p.stat().st_mtime_ns for p in out.glob("cells/*/result.json")} == before
    assert json.loads((out / bench.TUNE_FILE).read_text()) == table


@pytest.mark.heavy
def test_tune_around_a_table_runs_the_reduced_grid(local_ray, tmp_path, capsys):
    """``--tune --hparams T``: the step alone around T's choice, the exploration held at it, and the same
    extension rounds along the step: every row holds T's σ₀, the rows' α are lattice neighbours."""
    chosen = {"init_std": 1.0, "alpha": 0.006325}
    around = tmp_path / "t.json"
    around.write_text(json.dumps({"tasks": {"lqr": {"npg-w": {"hparams": chosen}}}}))
    out = tmp_path / "tune"
    argv = ["bench", "--tune", "--tasks", "lqr", "--methods", "npg-w", "--budget", "300", "--seeds", "2",
            "--hparams", str(around), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    rows = _rows(out)
    assert {float(r["init_std"]) for r in rows} == {1.0}
    alphas = sorted(float(r["alpha"]) for r in rows)
    assert {0.002, 0.006325, 0.02} <= set(alphas)
    assert 3 <= len(alphas) <= 3 + bench.tuning.ROUNDS
    lattice = [float(f"{0.006325 * 10 ** (k / 2):.4g}") for k in range(-6, 7)]
    assert all(any(math.isclose(a, v, rel_tol=1e-3) for v in lattice) for a in alphas)
    table = json.loads((out / bench.TUNE_FILE).read_text())
    entry = table["tasks"]["lqr"]["npg-w"]
    assert entry["hparams"]["init_std"] == 1.0 and entry["axes"]["init_std"] == "held"
    assert entry["axes"]["alpha"] in ("interior", "edge: rounds") and table["tuning"]["around"] == str(around)


def test_all_methods_and_seed_ranges():
    from npgpe.algorithms import learner_names

    methods = bench.all_methods()
    assert "npg-w" in methods and "npgpe" not in methods  # an alias of npg-w
    assert not set(bench.STUDY_VARIANTS) & set(methods)
    assert set(methods) | {"npgpe", *bench.STUDY_VARIANTS} == set(learner_names())
    assert bench.HELD_OUT_SEED != bench.TUNING_SEED and bench.HELD_OUT_SEED not in (*range(100), 1000, 2000)


@pytest.mark.parametrize("argv, named", [
    (["--tasks", "mars", "--methods", "npg-w", "--budget", "500", "--seeds", "2"], "mars"),
    (["--tasks", "lqr", "--methods", "npg-x", "--budget", "500", "--seeds", "2"], "npg-x"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "0", "--seeds", "2"], "--budget"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "5k", "--seeds", "2"], "--budget"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "0"], "--seeds"),
    (["--tasks", "lqr", "--methods", "npg-w,npg-w", "--budget", "500", "--seeds", "2"], "twice"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "500"], "--seeds"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "2", "--hparams", "missing.json"],
     "missing.json"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "2", "--label", "x"], "--label"),
    (["--report", "DIR", "--tasks", "lqr"], "--tasks"),
    (["--report", "DIR"], "no bench results"),
    (["--tune", "--tasks", "lqr", "--methods", "npg-w", "--budget", "500,1000", "--seeds", "2"], "one --budget"),
    (["--tune", "--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "2", "--hparams", "t.json"],
     "t.json"),
    (["--report", "DIR", "--tune"], "--tune"),
    (["--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "4", "--split-runs", "4"],
     "--split-runs"),
    (["--tune", "--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "2", "--split-runs", "8"],
     "--split-runs"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, named):
    out = tmp_path / "out"
    argv = [a.replace("DIR", str(out)) for a in argv]
    if "--report" not in argv:
        argv += ["--out", str(out)]
    assert_refused(["bench", "--quiet", *argv], out, named, capsys)


def test_bad_hparams_table_is_refused(tmp_path, capsys):
    table = tmp_path / "table.json"
    for content, named in (("{", "not valid JSON"), ('{"tasks": {"lqr": {"npg-w": 3}}}', "tasks.lqr.npg-w"),
                           ('{"tasks": {"lqr": {"npg-w": {"hparams": {"alpha": -1}}}}}', "alpha")):
        table.write_text(content)
        assert main(["bench", "--tasks", "lqr", "--methods", "npg-w", "--budget", "500", "--seeds", "2",
                     "--hparams", str(table), "--out", str(tmp_path / "out"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and named in err, err
        assert not (tmp_path / "out").exists()


@pytest.mark.heavy
def test_several_bench_directories_report_as_one(bench_dir, tmp_path, capsys):
    other = tmp_path / "other"
    assert main([*ARGV[:4], "npg-w-diag", *ARGV[5:], "--out", str(other)]) == 0
    merged = bench.read_bench([bench_dir, other])
    assert sorted(k[2] for k in merged["cells"]) == ["npg-u", "npg-w", "npg-w-diag"]
    assert merged["spec"]["methods"] == ["npg-w", "npg-u", "npg-w-diag"] and merged["spec"]["runs"] == 4
    assert len(merged["spec"]["invocations"]) == len(bench.read_bench(bench_dir)["spec"]["invocations"]) + 1
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(bench_dir), str(other), "--doc", str(doc), "--reps", "50"]) == 0
    assert all(f"| {m} |" in doc.read_text() for m in ("npg-w", "npg-u", "npg-w-diag"))
    capsys.readouterr()
    assert main(["bench", "--report", str(bench_dir), str(bench_dir), "--doc", str(doc)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "holds cells another directory holds too" in err
    spec = json.loads((other / bench.BENCH_FILE).read_text())
    (other / bench.BENCH_FILE).write_text(json.dumps({**spec, "greedy_steps": 7}))
    assert main(["bench", "--report", str(bench_dir), str(other), "--doc", str(doc)]) == 2
    assert "greedy_steps 7" in capsys.readouterr().err


@pytest.mark.heavy
def test_the_aggregate_covers_the_tasks_run_at_its_budget_and_names_the_methods_left_out(bench_dir, tmp_path):
    """A bench where a task is run at one budget only and a method on one task only (crawler3 at 100 000
    steps and PPO on the crawlers, in the leaderboard): the aggregate of a budget holds the tasks run at
    it, and the methods run on all of them; the others are named."""
    crawlers, short = tmp_path / "crawlers", tmp_path / "short"
    assert main([*ARGV[:2], "crawler,crawler3", "--methods", "npg-w", *ARGV[5:], "--out", str(crawlers)]) == 0
    assert main([*ARGV[:2], "lqr,crawler", "--methods", "npg-w", "--budget", "300", *ARGV[7:], "--out",
                 str(short)]) == 0
    analysis = leaderboard.analyse([bench_dir, crawlers, short], reps=50)
    at_500, at_300 = analysis["results"][(500, "final")], analysis["results"][(300, "final")]
    assert at_500["tasks"] == ["lqr", "crawler", "crawler3"] and at_500["partial"] == ["npg-u"]
    assert at_300["tasks"] == ["lqr", "crawler"] and at_300["partial"] == [] and list(at_300["per_task"]) == \
        ["lqr", "crawler"]
    runs = bench.read_bench([bench_dir, crawlers, short])["cells"]
    for budget, result in ((500, at_500), (300, at_300)):
        assert set(result["overall"]["interval"]) == {"npg-w"}
        pooled = np.concatenate([bench.normalised(runs[(task, budget, "npg-w")]["final"],
                                                  *bench.reference_levels(task)) for task in result["tasks"]])
        assert result["overall"]["interval"]["npg-w"]["iqm"] == pytest.approx(stats.trim_mean(pooled, 0.25))
    text = leaderboard.markdown(analysis, {}, tmp_path)
    assert "not run on every task at this budget): npg-u." in text
    assert "All tasks together (lqr, crawler;" in text and "All tasks together (lqr, crawler, crawler3;" in text
    # the table of each budget is listed on its own (a budget may be tuned at its own horizon)
    lines = [line for line in text.splitlines() if line.startswith("Hyper-parameters at ")]
    assert [line.split(":")[0] for line in lines] == ["Hyper-parameters at 300 steps", "Hyper-parameters at 500 steps"]
    tuned = json.dumps(bench.load_hparams()["lqr"]["npg-w"], sort_keys=True)
    assert all(f"lqr/npg-w: {tuned}" in line for line in lines)


def test_a_bench_stopped_after_its_first_cell_reports_it_and_names_the_cells_not_run(local_ray, tmp_path,
                                                                                       monkeypatch, capsys):
    """An interrupt after the first of two cells (exit 130): --report reads the finished cell and names the
    other as not run yet; the same command then runs only that one, and the report names none."""
    out, doc = tmp_path / "stopped", tmp_path / "report.md"
    real = sweep._run_on_ray

    def first_then_interrupt(todo, *args):
        real(todo[:1], *args)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_run_on_ray", first_then_interrupt)
    assert main([*ARGV, "--out", str(out)]) == 130
    monkeypatch.undo()
    assert [r["learner"] for r in _rows(out)] == ["npg-w"]
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "50"]) == 0
    text = doc.read_text()
    assert "**Not run yet**" in text and "lqr/npg-u at 500" in text and "| npg-w | 4 |" in text
    assert "| npg-u |" not in text
    # no invocation ran to its end, so the wall time is the finished cell's own, read from its result.json
    own = json.loads(next((out / "cells").glob("*/result.json")).read_text())["wall_seconds"]
    assert "no invocation of the bench ran to its end" in text and "over 0 invocation" not in text
    assert f"its 1 finished cell(s) ran {own:.0f} s of wall time in all" in text
    assert main([*ARGV, "--out", str(out)]) == 0
    assert [r["learner"] for r in _rows(out)] == ["npg-w", "npg-u"]
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "50"]) == 0
    assert "Not run yet" not in doc.read_text() and "| npg-u | 4 |" in doc.read_text()


def test_a_refused_invocation_leaves_the_bench_spec_as_it_was(bench_dir, tmp_path, capsys):
    """The spec written before the cells run is put back when the sweep refuses its input (an address
    nothing listens on): the bench's report reads what it read before."""
    import shutil

    out = tmp_path / "bench"
    shutil.copytree(bench_dir, out)
    before = (out / "bench.json").read_bytes()
    code = main(["bench", "--tasks", "crawler", "--methods", "npg-w", "--budget", "300", "--seeds", "2",
                 "--out", str(out), "--address", "127.0.0.1:1", "--quiet"])
    assert code == 2 and "127.0.0.1:1" in capsys.readouterr().err
    assert (out / "bench.json").read_bytes() == before


def test_runs_split_when_a_tenth_or_more_lie_on_each_side_of_the_stuck_line():
    line = scoring.STUCK
    assert scoring.STUCK == 0.05 and scoring.SPLIT_SHARE == 0.1
    for stuck, of, split in ((2, 20, True), (18, 20, True), (1, 20, False), (19, 20, False), (0, 20, False),
                             (20, 20, False), (1, 5, True), (5, 50, True), (4, 50, False)):
        final = np.r_[np.full(stuck, line - 1e-9), np.full(of - stuck, line)]  # the line itself is not stuck
        assert bench.splits(final) is split, (stuck, of)
    assert bench.splits(np.array([-1.0, -1.0, 0.9, 0.8, 0.7]))  # diverged runs (−1) count as stuck


@pytest.mark.heavy
def test_a_cell_whose_runs_split_gets_more_runs_and_the_report_reads_them(local_ray, tmp_path, monkeypatch, capsys):
    """``--split-runs``: with the stuck line moved into the middle of NPG(w)'s four LQR runs (so that its
    runs split, half on each side), the bench runs NPG(w) again with 6 runs, whose first 4 are the
    4-run cell's bit for bit; the report's table has 6 runs, its aggregate the first 4 of each task."""
    out, other = tmp_path / "split", tmp_path / "crawler"
    assert main([*ARGV, "--out", str(out)]) == 0
    levels = bench.reference_levels("lqr")
    first = {r["learner"]: bench.normalised(json.loads((out / r["run_dir"] / "result.json").read_text())
                                            ["final_average_reward_per_trial"], *levels) for r in _rows(out)}
    line = float(np.median(first["npg-w"]))  # two of its four runs below, two above
    expected = sorted(m for m, x in first.items() if 2 <= np.sum(x < line) <= 2)  # 25 % each side, by hand
    assert "npg-w" in expected
    monkeypatch.setattr(scoring, "STUCK", line)
    monkeypatch.setattr(scoring, "SPLIT_SHARE", 0.5)
    capsys.readouterr()
    assert main([*ARGV, "--out", str(out), "--split-runs", "6"]) == 0
    rows = _rows(out)
    assert sorted((r["learner"], r["trials"]) for r in rows) == \
        sorted([("npg-w", "4"), ("npg-u", "4")] + [(m, "6") for m in expected])
    spec = json.loads((out / bench.BENCH_FILE).read_text())
    assert spec["split_runs"] == 6 and spec["split"] == [f"lqr/{m} at 500" for m in expected]
    assert [i["cells_ran"] for i in spec["invocations"]] == [2, len(expected)]
    six = next(r for r in rows if r["learner"] == "npg-w" and r["trials"] == "6")
    result = json.loads((out / six["run_dir"] / "result.json").read_text())
    assert bench.normalised(result["final_average_reward_per_trial"][:4], *levels).tolist() == first["npg-w"].tolist()
    cells = bench.read_bench(out)["cells"]
    assert len(cells[("lqr", 500, "npg-w")]["final"]) == 6 and len(cells[("lqr", 500, "npg-u")]["final"]) == \
        (6 if "npg-u" in expected else 4)

    assert main([*ARGV[:2], "crawler", "--methods", "npg-w", *ARGV[5:], "--out", str(other)]) == 0
    analysis = leaderboard.analyse([out, other], reps=50)
    overall = analysis["results"][(500, "final")]["overall"]
    assert overall["runs"]["npg-w"] == "4 × 2 tasks (the first of each)"
    crawler = bench.normalised(bench.read_bench(other)["cells"][("crawler", 500, "npg-w")]["final"],
                               *bench.reference_levels("crawler"))
    pooled = np.concatenate([first["npg-w"], crawler])
    assert overall["interval"]["npg-w"]["iqm"] == pytest.approx(stats.trim_mean(pooled, 0.25))
    assert analysis["results"][(500, "final")]["per_task"]["lqr"]["runs"]["npg-w"] == 6
    # the aggregate's stuck runs are counted over the runs it holds: 4 of each task, not lqr's 6
    six_runs = bench.normalised(result["final_average_reward_per_trial"], *levels)
    assert analysis["results"][(500, "final")]["per_task"]["lqr"]["stuck"]["npg-w"] == int(np.sum(six_runs < line))
    assert overall["stuck"]["npg-w"] == int(np.sum(first["npg-w"] < line) + np.sum(crawler < line))
    text = leaderboard.markdown(analysis, {}, tmp_path)
    assert "6 where a method's runs split" in text and "lqr/npg-w at 500" in text

    # a rerun with more runs that failed: the tables hold the first cell, the report says so apart
    failed_copy = tmp_path / "failed-rerun"
    import shutil

    shutil.copytree(out, failed_copy)
    rows_csv = _rows(failed_copy)
    for row in rows_csv:
        if row["learner"] == "npg-w" and row["trials"] == "6":
            row["status"], row["reason"] = "failed", "killed"
    with open(failed_copy / "results.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows_csv[0]))
        writer.writeheader()
        writer.writerows(rows_csv)
    data = bench.read_bench(failed_copy)
    assert len(data["cells"][("lqr", 500, "npg-w")]["final"]) == 4 and data["failed"] == []
    assert data["split_failed"] == [("lqr", 500, "npg-w", "killed")]
    text = leaderboard.markdown(leaderboard.analyse(failed_copy, reps=50), {}, tmp_path)
    assert "Failed cells" not in text and "Reruns with more runs that failed (the tables hold the first cell's " \
        "runs): lqr/npg-w at 500: killed" in text

    # a rerun runs nothing; a larger cell whose first runs differ from the smaller one's is refused
    assert main([*ARGV, "--out", str(out), "--split-runs", "6"]) == 0
    assert [i["cells_ran"] for i in json.loads((out / bench.BENCH_FILE).read_text())["invocations"]][-1] == 0
    result["final_average_reward_per_trial"][0] += 1e-9
    (out / six["run_dir"] / "result.json").write_text(json.dumps(result))
    capsys.readouterr()
    assert main(["bench", "--report", str(out), "--doc", str(tmp_path / "x.md")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lqr/npg-w at 500 with 4 and 6 runs differ in their first 4 runs" in err[0], err
    assert not (tmp_path / "x.md").exists()


@pytest.mark.heavy
def test_a_split_rerun_whose_new_run_diverges_keeps_the_first_runs(local_ray, tmp_path, monkeypatch, capsys):
    """A trial that diverges stops alone (training.loop.train_chunk_alone), so a rerun with more runs in which
    a new run diverges still starts with the first cell's runs bit for bit: the report reads the larger cell,
    the diverged run counted as such. A larger cell written before trials stopped alone (every run NaN) is
    not the first cell's continuation: the report keeps the first cell's runs and names the rerun apart.
    (VPG(w) at α = 10 on crawler3: the 4-run cell finishes, run 4 of the 8 diverges at step 15.)"""
    table = tmp_path / "hparams.json"
    table.write_text(json.dumps({"tasks": {"crawler3": {"vpg-w": {"hparams": {"alpha": 10.0}}}}}))
    monkeypatch.setattr(bench, "splits", lambda final: True)  # as if the 4 runs split; the rule is tested above
    out = tmp_path / "b"
    assert main(["bench", "--tasks", "crawler3", "--methods", "vpg-w", "--budget", "300", "--seeds", "4",
                 "--hparams", str(table), "--out", str(out), "--num-cpus", "1", "--quiet", "--split-runs", "8"]) == 0
    rows = {r["trials"]: r for r in _rows(out)}
    results = {n: json.loads((out / r["run_dir"] / "result.json").read_text()) for n, r in rows.items()}
    assert not results["4"]["diverged"] and results["8"]["diverged"] and 4 in results["8"]["stopped_trials"]
    assert results["8"]["final_average_reward_per_trial"][:4] == results["4"]["final_average_reward_per_trial"]
    data = bench.read_bench(out)
    cell = data["cells"][("crawler3", 300, "vpg-w")]
    assert len(cell["final"]) == 8 and not np.isfinite(cell["final"][4]) and data["split_failed"] == []
    analysis = leaderboard.analyse(out, reps=20)
    assert analysis["results"][(300, "final")]["per_task"]["crawler3"]["diverged"]["vpg-w"] == \
        int(np.sum(~np.isfinite(cell["final"])))

    old = results["8"]  # as such a cell was written before: every run NaN, no stopped_trials
    old["final_average_reward_per_trial"] = [float("nan")] * 8
    old["greedy_average_reward_per_trial"] = [float("nan")] * 8
    del old["stopped_trials"]
    (out / rows["8"]["run_dir"] / "result.json").write_text(json.dumps(old))
    data = bench.read_bench(out)
    assert len(data["cells"][("crawler3", 300, "vpg-w")]["final"]) == 4 and data["failed"] == []
    assert len(data["split_failed"]) == 1 and "the rerun with 8 runs stopped" in data["split_failed"][0][3]
    capsys.readouterr()
    assert main(["bench", "--report", str(out), "--doc", str(tmp_path / "x.md"), "--reps", "20"]) == 0
    assert "crawler3/vpg-w at 300: the rerun with 8 runs stopped" in (tmp_path / "x.md").read_text()


@pytest.mark.parametrize("damage", ["cell result without a key", "results.csv without a column"])
def test_report_of_a_damaged_bench_is_one_line_and_status_2(bench_dir, tmp_path, capsys, damage):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(bench_dir, copy)
    if damage.startswith("cell"):
        result_path = copy / _rows(copy)[0]["run_dir"] / "result.json"
        result = json.loads(result_path.read_text())
        del result["final_average_reward_per_trial"]
        result_path.write_text(json.dumps(result))
    else:
        rows = _rows(copy)
        with open(copy / "results.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=[k for k in rows[0] if k != "run_dir"], extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
    capsys.readouterr()
    assert main(["bench", "--report", str(copy), "--doc", str(tmp_path / "x.md")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ("final_average_reward_per_trial" in err[0] or "results.csv line 2" in err[0]), err
    assert not (tmp_path / "x.md").exists()


def test_an_episodic_task_is_scored_by_its_own_evaluation_episodes_a_continuing_one_by_500_steps():
    """The bench's greedy score: 500 steps from rest on the crawlers and the LQR (the leaderboard's
    protocol), 10 whole evaluation episodes on a suite task (its ``greedy_steps``), never 500 steps
    of a 1000-step episode (which scored nothing: no evaluation episode ended)."""
    configs = {c.task: c for c in bench.cells(["swimmer", "lqr"], ["ars"], [1000], 1, {})}
    assert configs["lqr"].greedy_steps == bench.GREEDY_STEPS == 500
    assert configs["swimmer"].greedy_steps == 10 * 1000
    tuning = {c.task: c for c in bench.tune_cells(["swimmer", "crawler"], ["ars"], 1000, 1)}
    assert tuning["swimmer"].greedy_steps == 10 * 1000 and tuning["crawler"].greedy_steps == 500


def test_a_suite_task_is_normalised_by_the_published_ars_return_from_whole_zero_policy_episodes():
    """low: the greedy return of w = 0 over the task's own evaluation episodes (never 500 steps);
    reference: the zoo's published ARS return (tasks/gym.py)."""
    import gymnasium as gym

    low, reference = bench.reference_levels("hopper", rows=2)
    assert reference == 3344.0
    returns = []
    for seed in range(10):  # gymnasium itself, zero actions, whole episodes, other reset seeds
        env = gym.make("Hopper-v5")
        env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(np.zeros(3))
            total, done = total + r, terminated or truncated
        returns.append(total)
        env.close()
    assert low == pytest.approx(np.mean(returns), rel=0.05) and 0 < low < reference



@pytest.mark.heavy
def test_a_held_out_bench_on_a_task_the_table_does_not_tune_says_so(local_ray, tmp_path, capsys):
    """A held-out bench on a task its --hparams table does not tune (the default table holds the crawlers and
    the LQR only; here a table of the crawler alone) runs the registered defaults there: the command's last
    lines and the report name the task."""
    table = tmp_path / "hparams.json"
    table.write_text(json.dumps({"tasks": {"crawler": {"npg-w": {"hparams": {"alpha": 0.1}}}}}))
    out = tmp_path / "b"
    assert main(["bench", "--tasks", "lqr", "--methods", "npg-w", "--budget", "300", "--seeds", "2",
                 "--hparams", str(table), "--out", str(out), "--quiet", "--num-cpus", "1"]) == 0
    assert "has no tuned hyper-parameters for lqr:" in capsys.readouterr().err
    assert json.loads((out / bench.BENCH_FILE).read_text())["untuned_tasks"] == ["lqr"]
    assert main(["bench", "--report", str(out), "--doc", str(tmp_path / "x.md"), "--reps", "20"]) == 0
    assert "Not tuned: the cells of lqr ran every method's registered defaults" in (tmp_path / "x.md").read_text()


@pytest.mark.heavy
def test_an_episodic_tasks_table_gives_its_iqm_as_a_return(local_ray, bench_dir, tmp_path):
    """A suite task's score is a return per episode, the crawler's and the LQR's a reward per step: the
    column of the IQM in the task's own unit says which."""
    out = tmp_path / "swimmer"
    assert main(["bench", "--tasks", "swimmer", "--methods", "ars", "--budget", "300", "--seeds", "2", "--quiet",
                 "--out", str(out)]) == 0
    text = leaderboard.markdown(leaderboard.analyse([out, bench_dir], reps=20), {}, tmp_path)
    for block in text.split("\nswimmer:\n")[1:]:
        assert block.splitlines()[1].endswith("| IQM, return |")
    for block in text.split("\nlqr:\n")[1:]:
        assert block.splitlines()[1].endswith("| IQM, reward per step |")
    assert text.count("\nswimmer:\n") == text.count("\nlqr:\n") == 2  # final and greedy
