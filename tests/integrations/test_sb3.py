"""npgpe.sb3.RecordingCallback: a short real PPO run recorded, the .rrd read back with rerun.chunk.RrdReader.

Skipped without Stable-Baselines3 (the ``[baselines]`` extra).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

import npgpe  # noqa: F401  (registers the environments)
import tasks
from tasks import crawler

stable_baselines3 = pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is not installed: "
                                        "pip install -e '.[baselines]'")
from npgpe.integrations.sb3 import RecordingCallback  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
EPISODE = 100  # agent steps per episode here, so that a run of 256 steps crosses two resets
STEPS = 256    # PPO rollouts of 64 steps: learn() stops at exactly this many


def _read(path: Path) -> tuple[dict, dict]:
    """(static, temporal): entity -> column -> values; temporal rows sorted by step."""
    static: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    temporal: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream():
        target = (static if chunk.is_static else temporal)[chunk.entity_path]
        batch = chunk.to_record_batch()
        for name, column in zip(batch.schema.names, batch.columns):
            if pa.types.is_duration(column.type):
                column = column.cast(pa.int64())
            target[name].extend(column.to_pylist())
    for columns in temporal.values():
        order = np.argsort(columns["step"], kind="stable")
        for name in columns:
            columns[name] = [columns[name][i] for i in order]
    return {k: dict(v) for k, v in static.items()}, {k: dict(v) for k, v in temporal.items()}


def _scalars(columns: dict) -> np.ndarray:
    return np.array(columns["Scalars:scalars"], dtype=float)


def _ppo(task: str, **env_options):
    env = gym.make(f"npgpe/{tasks.get(task).gym_id}", max_episode_steps=EPISODE, **env_options)
    return stable_baselines3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=3, device="cpu")


@pytest.fixture(scope="module")
def crawler_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("sb3") / "ppo.rrd"
    model = _ppo("crawler")
    model.learn(STEPS, callback=RecordingCallback(path, window=50))
    episodes = [info["r"] for info in model.ep_info_buffer]
    return path, _read(path), episodes, model


def test_ppo_run_has_the_npgpe_joint_reward_and_3d_entities_with_a_row_per_step(crawler_run):
    path, (static, temporal), _, _ = crawler_run
    bodies = ["torso", *[crawler.load_model().body(b).name for b in range(2, crawler.load_model().nbody)]]
    expected = {"/trial/0/joints/angle", "/trial/0/joints/command", "/trial/0/reward", "/trial/0/exploration",
                *[f"/trial/0/robot/{b}" for b in bodies]}
    assert set(temporal) == expected  # no controller or theta entities: PPO has no ψ(s, w)
    for entity, columns in temporal.items():
        assert columns["step"] == list(range(STEPS)), entity
    joints = list(tasks.make_trials("crawler", [np.random.default_rng(0)]).joint_names)
    assert list(static["/trial/0/joints/angle"]["SeriesLines:names"][0]) == joints
    assert list(static["/trial/0/reward"]["SeriesLines:names"][0]) == ["reward", "average_reward"]
    assert _scalars(temporal["/trial/0/joints/angle"]).shape == (STEPS, len(joints))
    assert _scalars(temporal["/trial/0/exploration"]).shape == (STEPS, 2)
    assert any(entity.startswith("/world/") for entity in static)  # the floor
    period = crawler.CONTROL_PERIOD
    np.testing.assert_allclose(np.array(temporal["/trial/0/reward"]["sim_time"]) * 1e-9,
                               np.arange(STEPS) * period, atol=1e-9)


def test_logged_rewards_are_the_monitors_episodes_and_the_torso_moves_by_them(crawler_run):
    _, (_, temporal), episodes, _ = crawler_run
    rewards = _scalars(temporal["/trial/0/reward"])
    r = rewards[:, 0]
    # SB3's Monitor sums each episode's rewards itself (rounded to 6 decimals)
    assert len(episodes) == STEPS // EPISODE
    np.testing.assert_allclose([r[:EPISODE].sum(), r[EPISODE:2 * EPISODE].sum()], episodes, atol=1e-6)
    # the torso's pose (the physics) against the reward stream: x moves by r_t each step (eq.: r_t = Δx)
    torso_x = np.array([row[0][0] for row in temporal["/trial/0/robot/torso"]["Transform3D:translation"]])
    np.testing.assert_allclose(torso_x[1:EPISODE - 1] - torso_x[0], np.cumsum(r[1:EPISODE - 1]), atol=1e-5)
    # the average reward is the open 50-step window's: an independent running mean
    window_means = np.concatenate([np.cumsum(r[s:s + 50]) / np.arange(1, len(r[s:s + 50]) + 1)
                                   for s in range(0, STEPS, 50)])
    np.testing.assert_allclose(rewards[:, 1], window_means, rtol=1e-12, atol=1e-15)


def test_exploration_is_ppos_action_std_and_commands_the_servo_targets(crawler_run):
    _, (_, temporal), _, _ = crawler_run
    sigma = _scalars(temporal["/trial/0/exploration"])
    np.testing.assert_array_equal(sigma[0], [1.0, 1.0])  # SB3's log_std_init = 0 before any update
    # σ is the acting policy's: fixed during each 64-step rollout, updated between them
    blocks = sigma.reshape(STEPS // 64, 64, 2)
    assert np.all(blocks == blocks[:, :1])
    assert np.all(np.abs(np.diff(blocks[:, 0], axis=0)).max(axis=1) > 0)
    low, high = crawler.load_model().actuator_ctrlrange.T
    commands = _scalars(temporal["/trial/0/joints/command"])
    assert np.all(commands >= low - 1e-12) and np.all(commands <= high + 1e-12)
    angles = _scalars(temporal["/trial/0/joints/angle"])
    assert np.ptp(angles, axis=0).min() > 0  # the arm moved


def test_every_m_steps_and_a_task_without_a_model(tmp_path):
    path = tmp_path / "lqr.rrd"
    _ppo("lqr").learn(128, callback=RecordingCallback(path, every=3))
    static, temporal = _read(path)
    assert set(temporal) == {"/trial/0/joints/angle", "/trial/0/joints/command", "/trial/0/reward",
                             "/trial/0/exploration"}
    assert not [entity for entity in static if "/robot/" in entity or entity.startswith("/world")]
    for columns in temporal.values():
        assert columns["step"] == list(range(0, 128, 3))
    bound = gym.make("npgpe/LQR-v0").action_space.high[0]
    assert np.all(np.abs(_scalars(temporal["/trial/0/joints/command"])) <= bound)


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(ValueError, match="every must be a positive integer"):
        RecordingCallback(tmp_path / "x.rrd", every=0)
    model = _ppo("crawler")
    with pytest.raises(ValueError, match=r"trials \[1\] must be indices of the 1 environments"):
        model.learn(64, callback=RecordingCallback(tmp_path / "x.rrd", trials=[1]))


def test_sb3_baselines_record_flag_writes_a_replayable_file(tmp_path):
    out = tmp_path / "ppo.rrd"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "crawler",
                           "--algos", "ppo", "--steps", "64", "--seeds", "0", "--hparams", "n_steps=64",
                           "batch_size=32", "n_epochs=1", "--record", str(out), "--json", str(tmp_path / "r.json")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    _, temporal = _read(out)
    assert temporal["/trial/0/reward"]["step"] == list(range(64))
    cell = json.loads((tmp_path / "r.json").read_text())["cells"][0]
    assert cell["agent_steps_taken"] == 64 and 0.0 <= cell["greedy_actions_at_bounds"] <= 1.0


def test_greedy_rollout_counts_actions_clipped_to_the_bounds(tmp_path):
    """A PPO policy whose mean action is a constant c, saved and scored by the tool (--score): every component
    at a bound for c outside [0, 1], none inside."""
    torch = pytest.importorskip("torch")
    model = _ppo("crawler")
    with torch.no_grad():
        model.policy.action_net.weight.zero_()
        for mean, expected in [(5.0, 1.0), (-5.0, 1.0), (0.5, 0.0)]:
            model.policy.action_net.bias.fill_(mean)
            saved, out = tmp_path / f"ppo-{mean:g}.zip", tmp_path / f"score-{mean:g}.json"
            model.save(saved)
            done = subprocess.run([sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--score", str(saved),
                                   "--tasks", "crawler", "--algos", "ppo", "--seeds", "0", "--greedy-steps", "20",
                                   "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, done.stderr
            row = json.loads(out.read_text())["scores"][0]
            assert row["greedy_steps"] == 20 and row["greedy_actions_at_bounds"] == expected, mean
            # a constant action holds both servos still: the robot settles and barely moves
            assert abs(row["greedy_average_reward"]) < 0.01


def _bench_tool(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "lqr", "--algos",
                           "ppo", "--steps", "300", "--bench", str(out), "--runs", "2", "--hparams", "n_steps=64",
                           "batch_size=32", "n_epochs=1", *extra], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_sb3_bench_runs_follow_the_protocol_and_join_the_report(tmp_path):
    from npgpe.experiments import bench
    from npgpe.cli import main

    out = tmp_path / "sb3"
    assert _bench_tool(out).returncode == 0
    cell = out / "cells" / f"lqr-ppo-seed{bench.HELD_OUT_SEED}-300"
    result = json.loads((cell / "result.json").read_text())
    with np.load(cell / "curves.npz") as curves:
        curve, steps = curves["window_reward"], curves["steps"]
    assert curve.shape == (2, 100) and list(steps[:2]) == [3, 6] and steps[-1] == 300
    # the last 10 % of 300 steps are the last 10 windows of 3 steps
    assert result["final_average_reward_per_trial"] == pytest.approx(curve[:, -10:].mean(axis=1), rel=1e-12)
    assert result["greedy_steps"] == bench.GREEDY_STEPS and len(set(result["sb3_seeds"])) == 2
    assert all(taken >= 300 for taken in result["agent_steps_taken"])

    again = tmp_path / "again"  # the same seeds from SeedSequence(HELD_OUT_SEED): the same numbers
    assert _bench_tool(again).returncode == 0
    assert json.loads((again / cell.relative_to(out) / "result.json").read_text())["greedy_average_reward_per_trial"] \
        == result["greedy_average_reward_per_trial"]
    stamp = (cell / "result.json").stat().st_mtime_ns
    assert _bench_tool(out).returncode == 0 and (cell / "result.json").stat().st_mtime_ns == stamp  # not rerun

    ours = tmp_path / "npgpe"
    assert main(["bench", "--tasks", "lqr", "--methods", "npg-w", "--budget", "300", "--seeds", "2", "--out",
                 str(ours), "--quiet", "--num-cpus", "1"]) == 0
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(ours), str(out), "--doc", str(doc), "--reps", "50"]) == 0
    text = doc.read_text()
    assert "| ppo |" in text and "| npg-w |" in text
    assert main(["bench", "--report", str(out), str(again), "--doc", str(doc), "--reps", "50"]) == 2  # twice


def test_a_cell_whose_runs_split_gets_more_runs_and_its_first_runs_are_kept(tmp_path, monkeypatch):
    """--split-runs for PPO and SAC: a cell whose runs split is extended to N runs; the extension reads the
    stored runs back and trains the others, and equals a cell trained with N runs from the start, bit for
    bit (run k depends on k alone); the report reads the larger cell and names it."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sb3_baselines
    from npgpe.cli import main
    from npgpe.experiments import bench

    fresh, out = tmp_path / "fresh", tmp_path / "sb3"
    assert _bench_tool(fresh, "--runs", "3").returncode == 0  # after the fixture's --runs 2: three runs
    assert _bench_tool(out).returncode == 0
    name = f"lqr-ppo-seed{bench.HELD_OUT_SEED}-300"
    result = json.loads((out / "cells" / name / "result.json").read_text())
    hparams = result["hparams"]
    levels = bench.reference_levels("lqr")
    really = bench.splits(bench.normalised(result["final_average_reward_per_trial"], *levels))
    done = sb3_baselines.split_cell(out, "lqr", "ppo", 300, result, 3, hparams, 1)
    assert (done is not None) == really  # the rule itself is tested in tests/experiments/test_bench.py
    monkeypatch.setattr(bench, "splits", lambda final: True)  # as if they split
    larger = sb3_baselines.split_cell(out, "lqr", "ppo", 300, result, 3, hparams, 1)
    theirs = json.loads((fresh / "cells" / name / "result.json").read_text())
    for key in ("final_average_reward_per_trial", "greedy_average_reward_per_trial", "sb3_seeds", "agent_steps_taken"):
        assert larger[key] == theirs[key], key
    with np.load(out / "cells" / f"{name}-runs3" / "curves.npz") as a, np.load(fresh / "cells" / name / "curves.npz") as b:
        assert np.array_equal(a["window_reward"], b["window_reward"]) and np.array_equal(a["steps"], b["steps"])
    stamp = (out / "cells" / f"{name}-runs3" / "result.json").stat().st_mtime_ns
    assert sb3_baselines.split_cell(out, "lqr", "ppo", 300, result, 3, hparams, 1)["trials"] == 3
    assert (out / "cells" / f"{name}-runs3" / "result.json").stat().st_mtime_ns == stamp  # read back, not rerun
    sb3_baselines.write_bench_spec(out, 2, {"lqr": {"ppo": hparams}}, [], 3, ["lqr/ppo at 300"])
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "50"]) == 0
    text = doc.read_text()
    assert "3 where a method's runs split" in text and "lqr/ppo at 300" in text
    bad = _bench_tool(out, "--split-runs", "2")
    assert bad.returncode == 2 and "--split-runs" in bad.stderr and bad.stderr.count("\n") == 1, bad.stderr


def test_the_split_tables_hold_what_the_cells_now_are(tmp_path, monkeypatch):
    """results.csv and bench.json after --split-runs: a larger cell that a later invocation does not confirm
    (another learning rate, whose runs do not split) leaves the tables, so the report reads the new cell;
    a row lost to an interrupt after the cell's files were written comes back without a rerun."""
    sys.path.insert(0, str(ROOT / "tools"))
    import csv

    import sb3_baselines
    from npgpe.cli import main
    from npgpe.experiments import bench

    out = tmp_path / "sb3"
    base = ["--tasks", "lqr", "--algos", "ppo", "--steps", "300", "--bench", str(out), "--runs", "2",
            "--split-runs", "3", "--hparams", "n_steps=64", "batch_size=32", "n_epochs=1"]

    def rows():
        with open(out / "results.csv", newline="") as handle:
            return sorted((r["run_dir"], r["trials"]) for r in csv.DictReader(handle))

    name = f"cells/lqr-ppo-seed{bench.HELD_OUT_SEED}-300"
    monkeypatch.setattr(bench, "splits", lambda final: True)
    assert sb3_baselines.main(base) == 0
    assert rows() == [(name, "2"), (f"{name}-runs3", "3")]
    assert json.loads((out / bench.BENCH_FILE).read_text())["split"] == ["lqr/ppo at 300"]
    monkeypatch.setattr(bench, "splits", lambda final: False)
    assert sb3_baselines.main([*base, "learning_rate=1e-3"]) == 0  # a retuned rate whose runs do not split
    assert rows() == [(name, "2")]
    spec = json.loads((out / bench.BENCH_FILE).read_text())
    assert spec["split"] == [] and spec["split_runs"] == 3  # as npgpe bench: the rule ran, none split
    assert bench.read_bench(out)["cells"][("lqr", 300, "ppo")]["hparams"]["learning_rate"] == 1e-3
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "20"]) == 0

    (out / "results.csv").write_text("task,learner,steps,trials,status,reason,final_average_reward,"
                                     "greedy_average_reward,run_dir\n")  # as if interrupted before the row
    stamp = (out / name / "result.json").stat().st_mtime_ns
    assert sb3_baselines.main([*base, "learning_rate=1e-3"]) == 0
    assert rows() == [(name, "2")] and (out / name / "result.json").stat().st_mtime_ns == stamp


PPO_SMALL = {"n_steps": 64, "batch_size": 32, "n_epochs": 1}


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_run_whose_policy_turns_non_finite_stops_alone_and_counts_as_diverged(tmp_path, monkeypatch, when):
    """A PPO run whose policy's weights turn NaN, before it learns (SB3's Normal then refuses them with a
    ValueError) or in its last update, stops with NaN scores instead of ending the stage; the cell names it as
    npgpe names a trial that stopped alone, the other run is the run it is in any cell, and the report counts
    the stopped run as diverged."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sb3_baselines
    import torch
    from npgpe.cli import main

    class Broken(stable_baselines3.PPO):  # run 1's weights all NaN, before or after it learns
        def _break(self):
            if self.seed == seeds[1]:
                with torch.no_grad():
                    for parameter in self.policy.parameters():
                        parameter.fill_(float("nan"))

        def learn(self, *args, **kwargs):
            if when == "before":
                self._break()
            learnt = super().learn(*args, **kwargs)
            if when == "after":
                self._break()
            return learnt

    fine = sb3_baselines.run_cell(tmp_path / "fine", "lqr", "ppo", 300, 2, PPO_SMALL, 1)
    seeds = fine["sb3_seeds"]
    real = sb3_baselines.algorithm_class
    monkeypatch.setattr(sb3_baselines, "algorithm_class",
                        lambda algorithm, implementation="sb3": Broken if algorithm == "ppo" else real(algorithm))
    out = tmp_path / "sb3"
    result = sb3_baselines.run_cell(out, "lqr", "ppo", 300, 2, PPO_SMALL, 1)
    assert result["diverged"] and result["stopped_trials"] == [1] and "non-finite" in result["stop_reason"]
    assert np.isnan(result["final_average_reward_per_trial"][1]) and np.isnan(result["greedy_average_reward_per_trial"][1])
    for key in ("final_average_reward_per_trial", "greedy_average_reward_per_trial"):
        assert result[key][0] == fine[key][0], key
    sb3_baselines.write_bench_spec(out, 2, {"lqr": {"ppo": PPO_SMALL}}, [])
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "20"]) == 0
    row = next(line for line in doc.read_text().splitlines() if line.startswith("| ppo |"))
    assert row.split("|")[6].strip() == "1"  # the diverged column


def test_a_tuning_whose_every_run_stops_takes_the_smallest_rate_and_says_so(tmp_path, monkeypatch):
    """Where every run of every learning rate stops (a policy NaN from the start), no point is a choice by
    its scores: the table takes the smallest rate, the extension rounds look below it, and the entry says
    all_diverged, as npgpe bench --tune's does."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sb3_baselines
    import torch
    from npgpe.experiments import tuning

    class Broken(stable_baselines3.PPO):
        def learn(self, *args, **kwargs):
            with torch.no_grad():
                for parameter in self.policy.parameters():
                    parameter.fill_(float("nan"))
            return super().learn(*args, **kwargs)

    monkeypatch.setattr(sb3_baselines, "algorithm_class", lambda algorithm, implementation="sb3": Broken)
    doc = sb3_baselines.tune(tmp_path / "tune", ["lqr"], ["ppo"], 300, 2, PPO_SMALL, 1, reduced=True)
    entry = doc["tasks"]["lqr"]["ppo"]
    rates = sorted(float(r) for r in entry["grid"])
    assert len(rates) == 3 + tuning.ROUNDS and entry["hparams"]["learning_rate"] == rates[0] < 9.49e-5
    assert entry["all_diverged"] is True and entry["tuning_final_lower_quartile"] is None
    assert entry["axes"]["learning_rate"] == "edge: rounds"


def test_a_tuned_table_without_the_cell_is_refused(tmp_path):
    """--bench --tuned TABLE where TABLE has no entry for a task's algorithm: one line and exit 2, before any
    cell runs SB3's default rate unsaid."""
    table = tmp_path / "hparams.json"
    table.write_text(json.dumps({"tasks": {"crawler": {"ppo": {"hparams": {"learning_rate": 1e-3}}}}}))
    done = _bench_tool(tmp_path / "sb3", "--tuned", str(table))
    assert done.returncode == 2 and "lqr/ppo" in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert not (tmp_path / "sb3" / "cells").exists()


def test_an_interrupted_cell_keeps_its_finished_runs_and_measures_its_cpu(tmp_path, monkeypatch):
    """An interrupt during run 1 of a cell loses that run only: run 0 is kept (cell/run-0.json) and read back,
    and the cell then equals a cell trained without the interrupt, bit for bit; its result holds the CPU
    seconds of each run, and the report's "At equal compute" section shows PPO's."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sb3_baselines
    from npgpe.cli import main

    whole = sb3_baselines.run_cell(tmp_path / "whole", "lqr", "ppo", 300, 2, PPO_SMALL, 1)
    real, trained = sb3_baselines.bench_run, []

    def interrupted_at_run_1(task, algorithm, k, *args, **kwargs):
        if k == 1 and "interrupt" not in trained:
            trained.append("interrupt")
            raise KeyboardInterrupt
        trained.append(k)
        return real(task, algorithm, k, *args, **kwargs)

    monkeypatch.setattr(sb3_baselines, "bench_run", interrupted_at_run_1)
    out = tmp_path / "sb3"
    name = sb3_baselines.cell_name("lqr", "ppo", 300)
    with pytest.raises(KeyboardInterrupt):
        sb3_baselines.run_cell(out, "lqr", "ppo", 300, 2, PPO_SMALL, 1)
    assert (out / "cells" / name / "run-0.json").is_file() and not (out / "cells" / name / "result.json").exists()
    result = sb3_baselines.run_cell(out, "lqr", "ppo", 300, 2, PPO_SMALL, 1)
    assert trained == [0, "interrupt", 1]  # run 0 read back, not trained again
    for key in ("final_average_reward_per_trial", "greedy_average_reward_per_trial", "sb3_seeds", "agent_steps_taken"):
        assert result[key] == whole[key], key
    with np.load(out / "cells" / name / "curves.npz") as a, np.load(tmp_path / "whole" / "cells" / name / "curves.npz") as b:
        assert np.array_equal(a["window_reward"], b["window_reward"])
    assert not list((out / "cells" / name).glob("run-*.json"))  # the cell holds them now
    cpu = result["train_cpu_seconds_per_trial"]
    assert len(cpu) == 2 and all(c > 0 for c in cpu)
    assert result["cpu_seconds_per_trial_step"] == pytest.approx(sum(cpu) / sum(result["agent_steps_taken"]))
    sb3_baselines.write_bench_spec(out, 2, {"lqr": {"ppo": PPO_SMALL}}, [])
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "20"]) == 0
    text = doc.read_text()
    assert "### At equal compute" in text and f"| lqr, 300 | {result['cpu_seconds_per_trial_step'] * 1e3:.3g} |" in text


def test_a_bench_stopped_in_its_second_cell_reports_the_first_and_names_the_second(tmp_path, monkeypatch):
    """An interrupt in the second of two cells (lqr, then crawler): bench.json is already there, so
    --report reads the lqr cell and names crawler/ppo as not run yet."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sb3_baselines
    from npgpe.cli import main

    real = sb3_baselines.run_cell

    def interrupted_on_the_crawler(out, task, *args, **kwargs):
        if task == "crawler":
            raise KeyboardInterrupt
        return real(out, task, *args, **kwargs)

    monkeypatch.setattr(sb3_baselines, "run_cell", interrupted_on_the_crawler)
    out = tmp_path / "sb3"
    with pytest.raises(KeyboardInterrupt):
        sb3_baselines.main(["--tasks", "lqr", "crawler", "--algos", "ppo", "--steps", "300", "--bench", str(out),
                            "--runs", "2", "--hparams", "n_steps=64", "batch_size=32", "n_epochs=1"])
    spec = json.loads((out / "bench.json").read_text())
    assert spec["tasks"] == ["lqr", "crawler"] and spec["methods"] == ["ppo"] and spec["budgets"] == [300]
    doc = tmp_path / "LEADERBOARD.md"
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "20"]) == 0
    text = doc.read_text()
    assert "**Not run yet**" in text and "crawler/ppo at 300" in text and "| ppo | 2 |" in text


def test_sb3_learning_rate_tuning_chooses_the_best_cell_and_the_bench_uses_it(tmp_path):
    """--tune: nine learning rates around SB3's 3e-4, each a cell of the tuning seed, then the leaderboard's
    extension rounds toward an edge; the table names the rate whose runs have the best lower quartile of
    the final reward (read here from the cells' own files, by hand); --bench --tuned runs it."""
    from npgpe.experiments import bench, tuning

    tune_dir = tmp_path / "tune"
    tiny = ["--hparams", "n_steps=64", "batch_size=32", "n_epochs=1"]
    args = [sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "lqr", "--algos", "ppo",
            "--steps", "300", "--runs", "2"]
    assert subprocess.run([*args, "--tune", str(tune_dir), *tiny], cwd=ROOT, timeout=600).returncode == 0
    cells = sorted((tune_dir / "cells").glob(f"lqr-ppo-lr*-seed{bench.TUNING_SEED}-300"))

    def lower_quartile(cell):  # 2 runs: a quarter of the way from the lower to the higher
        low, high = sorted(json.loads((cell / "result.json").read_text())["final_average_reward_per_trial"])
        return low + 0.25 * (high - low)

    scores = {json.loads((c / "result.json").read_text())["hparams"]["learning_rate"]: lower_quartile(c) for c in cells}
    grid = [3e-4 * 10 ** (k / 4) for k in range(-4, 5)]
    assert all(any(rate == pytest.approx(g, rel=2e-3) for rate in scores) for g in grid)
    assert 9 <= len(scores) <= 9 + 2 * tuning.ROUNDS
    table = json.loads((tune_dir / "hparams.json").read_text())
    entry = table["tasks"]["lqr"]["ppo"]
    chosen = entry["hparams"]
    assert chosen["learning_rate"] == max(scores, key=scores.get) and chosen["n_steps"] == 64
    assert entry["tuning_final_lower_quartile"] == pytest.approx(max(scores.values()), rel=1e-12)
    extended = sorted(set(scores) - {r for r in scores if any(r == pytest.approx(g, rel=2e-3) for g in grid)})
    if not extended:  # no extension: the best was interior on the nine
        assert min(grid) * 1.01 < chosen["learning_rate"] < max(grid) * 0.99
    assert entry["axes"]["learning_rate"] in ("interior", "edge: bound", "edge: rounds")

    stamps = [(c / "result.json").stat().st_mtime_ns for c in cells]
    assert subprocess.run([*args, "--tune", str(tune_dir), *tiny], cwd=ROOT, timeout=600).returncode == 0
    assert [(c / "result.json").stat().st_mtime_ns for c in cells] == stamps  # resumed: nothing rerun

    out = tmp_path / "bench"
    assert subprocess.run([*args, "--bench", str(out), "--tuned", str(tune_dir / "hparams.json")], cwd=ROOT,
                          timeout=600).returncode == 0
    result = json.loads((out / "cells" / f"lqr-ppo-seed{bench.HELD_OUT_SEED}-300" / "result.json").read_text())
    assert result["hparams"] == chosen and result["seed"] == bench.HELD_OUT_SEED
    assert json.loads((out / bench.BENCH_FILE).read_text())["hparams"] == {"lqr": {"ppo": chosen}}
    bad = subprocess.run([*args, "--bench", str(out), "--tuned", str(tmp_path / "missing.json")], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--tuned" in bad.stderr and "missing.json" in bad.stderr


def test_the_reduced_learning_rate_tuning_runs_three_rates_half_a_decade_apart_and_says_so(tmp_path):
    """--tune --reduced: 9.49e-5, 3e-4 and 9.49e-4 (the nine-point axis' even points, so the same cells),
    extended in half decades toward an edge; every entry of the table says reduced."""
    from npgpe.experiments import bench, tuning

    tune_dir = tmp_path / "tune"
    args = [sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "lqr", "--algos", "ppo",
            "--steps", "300", "--runs", "2", "--hparams", "n_steps=64", "batch_size=32", "n_epochs=1"]
    assert subprocess.run([*args, "--tune", str(tune_dir), "--reduced"], cwd=ROOT, timeout=600).returncode == 0
    rates = sorted(json.loads((c / "result.json").read_text())["hparams"]["learning_rate"]
                   for c in (tune_dir / "cells").glob(f"lqr-ppo-lr*-seed{bench.TUNING_SEED}-300"))
    half_decades = [float(f"{3e-4 * 10 ** (k / 2):.3g}") for k in range(-4, 5)]
    assert {9.49e-5, 3e-4, 9.49e-4} <= set(rates) and set(rates) <= set(half_decades)
    assert len(rates) <= 3 + tuning.ROUNDS
    table = json.loads((tune_dir / "hparams.json").read_text())
    entry = table["tasks"]["lqr"]["ppo"]
    assert entry["reduced"] is True and "--reduced" in entry["source"] and entry["hparams"]["learning_rate"] in rates
    refused = subprocess.run([*args, "--reduced"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "--reduced goes with --tune" in refused.stderr


def test_tuning_around_a_rate_chosen_at_another_budget_runs_the_reduced_grid_about_it(tmp_path):
    """--tune --around TABLE (the 100 000-step column's tuning, as ``npgpe bench --tune --hparams``): the
    chosen rate × 10^{−½, 0, ½}, extended along that lattice; the entry says reduced and around what."""
    from npgpe.experiments import bench, tuning

    table = tmp_path / "at-20k.json"
    table.write_text(json.dumps({"tasks": {"lqr": {"ppo": {"hparams": {"learning_rate": 1e-3}}}}}))
    tune_dir = tmp_path / "tune"
    args = [sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "lqr", "--algos", "ppo",
            "--steps", "300", "--runs", "2", "--hparams", "n_steps=64", "batch_size=32", "n_epochs=1"]
    assert subprocess.run([*args, "--tune", str(tune_dir), "--around", str(table)], cwd=ROOT,
                          timeout=600).returncode == 0
    rates = sorted(json.loads((c / "result.json").read_text())["hparams"]["learning_rate"]
                   for c in (tune_dir / "cells").glob(f"lqr-ppo-lr*-seed{bench.TUNING_SEED}-300"))
    lattice = [float(f"{1e-3 * 10 ** (k / 2):.3g}") for k in range(-4, 5)]
    assert {3.16e-4, 1e-3, 3.16e-3} <= set(rates) and set(rates) <= set(lattice)
    assert len(rates) <= 3 + tuning.ROUNDS
    entry = json.loads((tune_dir / "hparams.json").read_text())["tasks"]["lqr"]["ppo"]
    assert entry["reduced"] is True and entry["around"] == {"learning_rate": 1e-3, "from": str(table)}
    assert f"--around {table}" in entry["source"] and entry["hparams"]["learning_rate"] in rates
    table.write_text(json.dumps({"tasks": {"lqr": {"ppo": {"hparams": {"learning_rate": -1}}}}}))
    for extra, named in ((["--tune", str(tmp_path / "t2"), "--around", str(table)], "learning rates outside"),
                         (["--around", str(table)], "--around goes with --tune")):
        refused = subprocess.run([*args, *extra], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert refused.returncode == 2 and named in refused.stderr and refused.stderr.count("\n") == 1, refused.stderr
    assert not (tmp_path / "t2" / "hparams.json").exists()

    # a rate at the bound: the grid's point beyond it is not run; a method the table leaves out: around SB3's default
    table.write_text(json.dumps({"tasks": {"lqr": {"ppo": {"hparams": {"learning_rate": 0.03}},
                                                     "sac": {"hparams": {"learning_rate": 1e-3}}}}}))
    near = tmp_path / "near"
    assert subprocess.run([*args, "--tune", str(near), "--around", str(table)], cwd=ROOT, timeout=600).returncode == 0
    rates = {json.loads((c / "result.json").read_text())["hparams"]["learning_rate"]
             for c in (near / "cells").glob("lqr-ppo-lr*")}
    assert {0.00949, 0.03} <= rates and max(rates) == 0.03
    missing = tmp_path / "missing"
    table.write_text(json.dumps({"tasks": {"lqr": {"sac": {"hparams": {"learning_rate": 1e-3}}}}}))
    assert subprocess.run([*args, "--tune", str(missing), "--around", str(table)], cwd=ROOT,
                          timeout=600).returncode == 0
    entry = json.loads((missing / "hparams.json").read_text())["tasks"]["lqr"]["ppo"]
    assert entry["around"]["learning_rate"] == 3e-4 and {9.49e-5, 3e-4, 9.49e-4} <= set(map(float, entry["grid"]))


def _sac_bench(out: Path, implementation: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "lqr", "--algos",
                           "sac", "--steps", "150", "--bench", str(out), "--runs", "2", "--hparams", "learning_starts=50",
                           "--implementation", implementation], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_sac_in_sbx_is_its_own_cell_beside_sb3s(tmp_path):
    """--implementation sbx: SBX's SAC (JAX) under the same protocol, in a cell of its own that says so; a
    rerun reads it back; SB3's cell of the same settings is another."""
    pytest.importorskip("sbx", reason="SBX is not installed: pip install sbx-rl")
    from npgpe.experiments import bench

    out = tmp_path / "sac"
    done = _sac_bench(out, "sbx")
    assert done.returncode == 0, done.stderr
    cell = out / "cells" / f"lqr-sac-sbx-seed{bench.HELD_OUT_SEED}-150"
    result = json.loads((cell / "result.json").read_text())
    assert result["implementation"] == "sbx" and result["learner"] == "sac-sbx" and result["trials"] == 2
    assert all(np.isfinite(result["final_average_reward_per_trial"]))
    stamp = (cell / "result.json").stat().st_mtime_ns
    assert _sac_bench(out, "sbx").returncode == 0 and (cell / "result.json").stat().st_mtime_ns == stamp
    assert _sac_bench(out, "sb3").returncode == 0
    theirs = json.loads((out / "cells" / f"lqr-sac-seed{bench.HELD_OUT_SEED}-150" / "result.json").read_text())
    assert theirs["implementation"] == "sb3" and theirs["learner"] == "sac"
    from npgpe.cli import main

    doc = tmp_path / "LEADERBOARD.md"  # both in one report, each its own row
    assert main(["bench", "--report", str(out), "--doc", str(doc), "--reps", "50"]) == 0
    text = doc.read_text()
    assert "| sac |" in text and "| sac-sbx |" in text


def test_sbx_without_a_bench_is_a_one_line_error(tmp_path):
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", "lqr", "--algos",
                           "sac", "--steps", "150", "--implementation", "sbx", "--json", str(tmp_path / "x.json")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "--bench or --tune" in done.stderr, done.stderr
    assert not (tmp_path / "x.json").exists()
