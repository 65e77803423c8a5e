"""``npgpe sweep`` on a real two-node Ray cluster started here: the same numbers as one-by-one runs, a
killed worker retried, an interrupted sweep resumed, bad input refused before Ray starts."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from npgpe.experiments import sweep
from npgpe.training import train
from npgpe.cli import main
from npgpe.experiments.stats import interquartile_mean
from test_cli import LEARNING_KEYS, assert_refused

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # α = 1e300, on purpose
ROOT = Path(__file__).resolve().parents[2]

# 8 cells: 2 learners × α ∈ {0.1, 1e300} × 2 seeds. NPG(w) at α = 1e300 diverges within a few steps (a
# result, not a failure); α = 0.1 runs all 1500 steps, long enough for a worker to be killed mid-cell.
SPEC = dict(tasks="lqr", learners="npg-w,npg-u", grid=["alpha=0.1,1e300"], seeds="0-1", steps=1500, trials=2)


def _assert_same_run(a: Path, b: Path) -> None:
    """The learning keys and curves of two run directories, exactly (NaN equal to NaN: diverged runs)."""
    ra, rb = (json.loads((d / "result.json").read_text()) for d in (a, b))
    for key in LEARNING_KEYS:
        assert json.dumps(ra[key]) == json.dumps(rb[key]), key
    with np.load(a / "curves.npz") as ca, np.load(b / "curves.npz") as cb:
        assert ca.files == cb.files
        for key in ca.files:
            assert np.array_equal(ca[key], cb[key], equal_nan=True), key


def _spec(**changes) -> sweep.Spec:
    return sweep.Spec.from_flags(**{**SPEC, **changes})


@pytest.fixture(scope="module")
def cluster():
    """A head and one worker node of one CPU each; the driver is this process."""
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": True})
    nodes.add_node(num_cpus=1)
    ray.init(address=nodes.address, logging_level=logging.ERROR, log_to_driver=False,
             job_config=ray.job_config.JobConfig(code_search_path=[str(ROOT)]))
    nodes.wait_for_nodes()
    yield nodes
    ray.shutdown()
    nodes.shutdown()


@pytest.fixture(scope="module")
def one_by_one(tmp_path_factory):
    """Each cell run alone with npgpe.train in this process: cell id -> its run directory."""
    base = tmp_path_factory.mktemp("one-by-one")
    dirs = {}
    for config in _spec().cells():
        dirs[sweep.cell_id(config)] = base / sweep.cell_name(config)
        train(config, dirs[sweep.cell_id(config)])
    return dirs


def _assert_table_matches(report, one_by_one, out: Path):
    """Every cell done, its run directory equal to the one-by-one run, results.csv holding its numbers."""
    assert report["failed"] == 0 and report["done"] == len(one_by_one) == 8
    with open(out / sweep.RESULTS_FILE) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 8
    for row in table:
        cid = next(c for c in one_by_one if c.startswith(row["cell"]))
        _assert_same_run(out / row["run_dir"], one_by_one[cid])
        reference = json.loads((one_by_one[cid] / "result.json").read_text())
        assert row["status"] == "done"
        assert row["diverged"] == str(reference["diverged"])
        for key in ("final_average_reward", "greedy_average_reward"):
            assert np.array_equal(float(row[key]), reference[key], equal_nan=True), key
    diverged = {(row["learner"], row["alpha"], row["seed"]) for row in table if row["diverged"] == "True"}
    assert diverged == {("npg-w", "1e+300", "0"), ("npg-w", "1e+300", "1")}  # as the one-by-one runs, asserted above
    assert {row["alpha"] for row in table} == {"0.1", "1e+300"}


def _cell_tasks(name_prefix: str = "cell:"):
    from ray.util.state import list_tasks

    return [t for t in list_tasks(limit=1000, raise_on_missing_output=False) if t.name.startswith(name_prefix)]


def _cell_tasks_when(holds, wait_s: float = 60.0):
    """The cell tasks, read until ``holds(tasks)`` or ``wait_s`` passes. Ray's state API hears of a task from
    the node that ran it, asynchronously (each worker flushes its task events about once a second), so a
    list read just after the sweep returns may lack the other node's cells."""
    deadline = time.monotonic() + wait_s
    while not holds(tasks := _cell_tasks()) and time.monotonic() < deadline:
        time.sleep(0.5)
    return tasks


# ----------------------------------------------------------------------------- before Ray
BAD_INPUTS = [
    (["--task", "lqr", "--learner", "ppo", "--steps", "10"], "ppo"),
    (["--task", "walker", "--learner", "npg-w", "--steps", "10"], "walker"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--grid", "alpha"], "KEY=VALUE"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--grid", "alpha=0.1,0.1"], "twice"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--grid", "alpha=0.1,-1"], "alpha"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--grid", "no_such_key=1,2"], "no_such_key"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--seeds", "5-2"], "--seeds"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--sample", "alpha=loguniform:0:1", "--samples", "2"],
     "LOW > 0"),
    (["--task", "lqr", "--learner", "npg-w"], "--steps"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--address", "127.0.0.1:1"], "127.0.0.1:1"),
    (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--address", "head"], "HOST:PORT"),
]


@pytest.mark.parametrize("argv,named", BAD_INPUTS, ids=[" ".join(a[-2:]) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, named):
    out = tmp_path / "sweep"
    assert_refused(["sweep", "--out", str(out), "--quiet", *argv], out, named, capsys)


def test_bad_toml_and_unwritable_out_are_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('task = "lqr"\nagent = ["npg-w"\n')
    unknown = tmp_path / "unknown.toml"
    unknown.write_text('task = "lqr"\nlearner = "npg-w"\nseeds = "0"\nsteps = 10\nalpha = 0.1\n')
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for argv, named in ((["--config", str(bad), "--out", str(tmp_path / "s")], "not valid TOML"),
                        (["--config", str(unknown), "--out", str(tmp_path / "s")], "unknown key alpha"),
                        (["--config", str(tmp_path / "none.toml"), "--out", str(tmp_path / "s")], "none.toml"),
                        (["--config", str(unknown), "--seeds", "3", "--out", str(tmp_path / "s")], "drop --seeds"),
                        (["--task", "lqr", "--learner", "npg-w", "--steps", "10", "--out", str(blocker / "sub")],
                         "cannot write")):
        assert main(["sweep", "--quiet", *argv]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and named in err and "Traceback" not in err, err
    assert not (tmp_path / "s").exists() and blocker.read_text() == ""


def test_toml_and_flags_give_the_same_cells(tmp_path):
    toml = tmp_path / "sweep.toml"
    toml.write_text('task = "lqr"\nlearner = ["npg-w", "npg-u"]\nseeds = "0-1"\nsteps = 1500\ntrials = 2\n'
                    '[grid]\nalpha = [0.1, 1e300]\n')
    from_toml = [sweep.cell_id(c) for c in sweep.Spec.from_toml(toml).cells()]
    assert from_toml == [sweep.cell_id(c) for c in _spec().cells()] and len(set(from_toml)) == 8
    toml.write_text(toml.read_text().replace("learner =", "agent ="))  # the key's old name
    assert [sweep.cell_id(c) for c in sweep.Spec.from_toml(toml).cells()] == from_toml


def test_cell_ids_did_not_move_with_the_rename_of_agent_to_learner():
    """The id of a cell is the hash of its canonical form with the key names it was first computed
    with; here computed independently from that form, with ``agent`` for the learner."""
    import hashlib

    config = sweep.make_config(task="lqr", learner="npg-w", steps=100, seed=3)
    form = {**sweep.canonical(config)}
    form["agent"] = form.pop("learner")
    assert sweep.cell_id(config) == hashlib.sha256(json.dumps(form, sort_keys=True).encode()).hexdigest()


def test_cell_identity_is_the_config_completed_by_its_defaults():
    from npgpe.training import default_hparams

    plain = sweep.make_config(task="lqr", learner="npg-w", steps=100)
    explicit = sweep.make_config(task="lqr", learner="npg-w", steps=100, workers=3,
                                 hparams={"alpha": default_hparams("npg-w", "lqr")["alpha"]})
    other_seed = sweep.make_config(task="lqr", learner="npg-w", steps=100, seed=1)
    assert sweep.cell_id(plain) == sweep.cell_id(explicit) != sweep.cell_id(other_seed)


def test_a_neutral_option_at_its_default_is_no_part_of_a_cells_identity():
    """NPG(u)'s trust region (trust_kl, trust_window) came after npg-u cells were kept: at its defaults the
    id is the hash of the completed config without those two keys, as it was before they existed; set,
    it is a different cell."""
    import hashlib

    from npgpe.training.api import resolved_config

    config = sweep.make_config(task="lqr", learner="npg-u", steps=100, seed=3, hparams={"alpha": 0.1})
    explicit = sweep.make_config(task="lqr", learner="npg-u", steps=100, seed=3,
                                 hparams={"alpha": 0.1, "trust_kl": 0.0, "trust_window": 1000})
    form = resolved_config(config.to_json())
    form.pop("workers")
    assert {"trust_kl", "trust_window"} <= set(form["hparams"])
    form["hparams"] = {k: v for k, v in form["hparams"].items() if k not in ("trust_kl", "trust_window")}
    form["agent"] = form.pop("learner")
    before = hashlib.sha256(json.dumps(form, sort_keys=True).encode()).hexdigest()
    assert sweep.cell_id(config) == sweep.cell_id(explicit) == before
    bounded = sweep.make_config(task="lqr", learner="npg-u", steps=100, seed=3,
                                hparams={"alpha": 0.1, "trust_kl": 0.5})
    assert sweep.cell_id(bounded) != before
    # trust_window is neutral only while the region is off: with δ > 0 it is part of the identity
    assert "trust_window" in sweep.canonical(bounded)["hparams"]
    assert "trust_window" not in sweep.canonical(explicit)["hparams"]


def test_random_samples_are_shared_by_learners_and_in_range():
    spec = _spec(grid=[], sample=["alpha=loguniform:0.001:0.1", "init_std=uniform:0.2:1"], samples=3,
                 sample_seed=7)
    points = spec.points()
    assert len(points) == 3 and len(spec.cells()) == 2 * 3 * 2
    rng = np.random.default_rng(7)  # drawn in key order: alpha, init_std
    for point in points:
        assert point["alpha"] == pytest.approx(0.001 * 100 ** rng.uniform(), rel=1e-12)
        assert point["init_std"] == pytest.approx(0.2 + 0.8 * rng.uniform(), rel=1e-12)
    per_learner = {}
    for c in spec.cells():
        per_learner.setdefault(c.learner, []).append(c.hparams)
    assert per_learner["npg-w"] == per_learner["npg-u"]


def test_interquartile_mean_is_the_25_percent_trimmed_mean():
    from scipy.stats import trim_mean

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 5, 8, 11, 12):
        x = rng.standard_cauchy(n)
        assert interquartile_mean(x) == pytest.approx(trim_mean(x, 0.25), rel=1e-12)
    assert interquartile_mean([1.0, np.nan, 3.0]) == 2.0


def test_welch_t_is_scipys_unequal_variance_t():
    from scipy.stats import ttest_ind

    from npgpe.experiments.stats import welch_t

    rng = np.random.default_rng(4)
    for na, nb in ((2, 2), (5, 9), (100, 7)):
        a, b = rng.normal(0.3, 1.0, na), rng.normal(0.0, 3.0, nb)
        assert welch_t(a, b) == pytest.approx(ttest_ind(a, b, equal_var=False).statistic, rel=1e-12)
    assert np.isnan(welch_t([1.0, 1.0], [2.0, 2.0]))  # both constant: no spread to scale by


# ----------------------------------------------------------------------------- on the cluster
@pytest.mark.heavy
def test_sweep_on_two_nodes_equals_one_by_one_runs(cluster, one_by_one, tmp_path):
    out = tmp_path / "sweep"
    report = sweep.run_sweep(_spec(), out, retries=0)
    _assert_table_matches(report, one_by_one, out)
    assert report["reused"] == 0 and len(report["ran"]) == 8
    finished = [t for t in _cell_tasks_when(lambda ts: sum(t.state == "FINISHED" for t in ts) >= 8)
                if t.state == "FINISHED"]
    assert len(finished) == 8 and len({t.node_id for t in finished}) == 2  # both nodes ran cells
    with open(out / sweep.SUMMARY_FILE) as f:
        summary = list(csv.DictReader(f))
    assert len(summary) == 4 and all(row["cells"] == "2" for row in summary)
    for row in summary:
        finals = [json.loads((d / "result.json").read_text())["final_average_reward"] for d in one_by_one.values()
                  if d.name.startswith(f"lqr-{row['learner']}-")
                  and json.loads((d / "config.json").read_text())["config"]["hparams"]["alpha"] == float(row["alpha"])]
        finite = [v for v in finals if np.isfinite(v)]
        assert float(row["final_average_reward_n"]) == len(finite)
        if finite:
            assert float(row["final_average_reward_mean"]) == pytest.approx(np.mean(finite), rel=1e-12)


def _running_cells(node) -> list[int]:
    """Pids of the Ray workers of ``node`` executing a cell now. A Ray worker's process title is
    ``ray::<task name>`` while it runs a task (``ray::IDLE`` otherwise), read from /proc at once;
    Ray's state API reports task states a second or more late, long enough to miss a short cell."""
    import psutil

    pids = []
    for process in psutil.Process(node.all_processes["raylet"][0].process.pid).children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if process.cmdline()[:1] and process.cmdline()[0].startswith("ray::cell:"):
                pids.append(process.pid)
    return pids


def _kill_one_running_cell(cluster, stop: threading.Event) -> list[int]:
    """SIGKILL the worker process of the first cell seen running, on either node."""
    killed = []
    while not stop.is_set() and not killed:
        for node in cluster.list_all_nodes():
            with contextlib.suppress(Exception):
                if running := _running_cells(node):
                    os.kill(running[0], signal.SIGKILL)
                    killed.append(running[0])
                    break
        time.sleep(0.02)
    return killed


def _sweep_while_killing(cluster, spec, out, retries):
    report, stop = {}, threading.Event()
    driver = threading.Thread(target=lambda: report.update(sweep.run_sweep(spec, out, retries=retries)))
    driver.start()
    killed = _kill_one_running_cell(cluster, stop)
    driver.join(timeout=120)
    stop.set()
    assert killed and not driver.is_alive()
    return report


@pytest.mark.heavy
def test_a_killed_worker_is_retried_and_the_table_has_the_same_numbers(cluster, one_by_one, tmp_path):
    out = tmp_path / "sweep"
    report = _sweep_while_killing(cluster, _spec(), out, retries=2)
    _assert_table_matches(report, one_by_one, out)
    rerun = lambda ts: any(t.attempt_number >= 1 for t in ts)  # noqa: E731
    assert rerun(_cell_tasks_when(rerun))  # the killed cell ran again


def test_a_cell_killed_past_its_retries_fails_with_the_reason_and_the_others_go_on(cluster, one_by_one, tmp_path):
    out = tmp_path / "sweep"
    report = _sweep_while_killing(cluster, _spec(grid=["alpha=0.1"], seeds="0", learners="npg-w,npg-u"), out, retries=0)
    assert report["done"] == 1 and report["failed"] == 1
    failed, = [r for r in report["rows"] if r["status"] == "failed"]
    assert failed["reason"] and "\n" not in failed["reason"] and "died" in failed["reason"].lower()
    assert not list((out / "cells").glob(f"*{failed['cell']}*"))
    done, = [r for r in report["rows"] if r["status"] == "done"]
    _assert_same_run(out / done["run_dir"], next(d for c, d in one_by_one.items() if c.startswith(done["cell"])))


@pytest.mark.heavy
def test_an_interrupted_sweep_resumes_without_rerunning_finished_cells(cluster, one_by_one, tmp_path):
    """`npgpe sweep` in its own process on the cluster, sent SIGTERM after 3 cells; the same cells again
    (here, from this process) run only those without a result."""
    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "npgpe.cli", "sweep", "--task", SPEC["tasks"], "--learner", SPEC["learners"],
            "--grid", *SPEC["grid"], "--seeds", SPEC["seeds"], "--steps", str(SPEC["steps"]), "--trials",
            str(SPEC["trials"]), "--out", str(out), "--address", cluster.address, "--quiet"]
    driver = subprocess.Popen(argv, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and driver.poll() is None:
        with contextlib.suppress(OSError):
            if len((out / sweep.RESULTS_FILE).read_text().splitlines()) > 3:  # a header and 3 cells
                break
        time.sleep(0.05)
    driver.send_signal(signal.SIGTERM)
    err = driver.communicate(timeout=60)[1]
    assert driver.returncode == 128 + signal.SIGTERM and len(err.strip().splitlines()) == 1, err
    assert "the same command runs the rest" in err
    # a cell being written when the signal came is left in .staging-NAME, never under its own name
    finished = {p.name: (p / "result.json").stat().st_mtime_ns for p in (out / "cells").iterdir()
                if not p.name.startswith(".staging-")}
    assert 3 <= len(finished) < 8

    report = sweep.run_sweep(_spec(), out)
    assert report["reused"] == len(finished) and len(report["ran"]) == 8 - len(finished)
    assert not {sweep.cell_name(c) for c in _spec().cells() if sweep.cell_id(c) in report["ran"]} & set(finished)
    assert all((out / "cells" / name / "result.json").stat().st_mtime_ns == mtime for name, mtime in finished.items())
    _assert_table_matches(report, one_by_one, out)
    assert sorted(p.name for p in (out / "cells").iterdir()) == sorted(sweep.cell_name(c) for c in _spec().cells())
    again = sweep.run_sweep(_spec(), out)  # nothing left: Ray is not even asked
    assert again["reused"] == 8 and again["ran"] == []


@pytest.mark.heavy
def test_a_lost_node_leaves_a_complete_table_with_the_same_numbers(cluster, one_by_one, tmp_path):
    """The worker node removed (its raylet and workers killed) while it runs cells; they are rerun on
    the head. Last in this file: the cluster has one node afterwards."""
    out = tmp_path / "sweep"
    report, seen_running = {}, threading.Event()
    driver = threading.Thread(target=lambda: report.update(sweep.run_sweep(_spec(), out, retries=2)))
    driver.start()
    worker_node = next(node for node in cluster.list_all_nodes() if node is not cluster.head_node)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not seen_running.is_set():
        if _running_cells(worker_node):
            seen_running.set()
        time.sleep(0.02)
    cluster.remove_node(worker_node)
    driver.join(timeout=120)
    assert seen_running.is_set() and not driver.is_alive()
    _assert_table_matches(report, one_by_one, out)
