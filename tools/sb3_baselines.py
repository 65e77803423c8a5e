"""Stable-Baselines3's PPO and SAC on the project's tasks, scored with the project's greedy evaluation.

    pip install -e ".[baselines]" --extra-index-url https://download.pytorch.org/whl/cpu
    python tools/sb3_baselines.py [--tasks crawler lqr] [--algos ppo sac] [--steps 20000] [--seeds 0 1 ...]
                                  [--hparams KEY=VALUE ...] [--torch-threads 1] [--json PATH] [--record PATH]
    python tools/sb3_baselines.py --tune DIR [--runs 4] [--reduced] ...      # the learning-rate tuning
    python tools/sb3_baselines.py --tune DIR --around TUNED/hparams.json --steps 100000 ...  # at another budget
    python tools/sb3_baselines.py --bench DIR [--runs 20] [--split-runs 50] [--tuned DIR/hparams.json] ...
    python tools/sb3_baselines.py --bench DIR --implementation sbx ...   # SBX's port (pip install -e ".[sbx]")
    python tools/sb3_baselines.py --score MODEL.zip --tasks crawler --algos ppo [--seeds 0] [--greedy-steps N]

Each (task, algorithm, seed) cell trains SB3's algorithm with its default hyper-parameters (``--hparams``
overrides, e.g. ``learning_rate=1e-3``) for ``--steps`` agent steps on ``gym.make(npgpe/...)`` (episodes
of 1000 steps, as registered), seeded with the seed. It is then scored as ``npgpe.evaluate`` scores a
controller: the mean reward per step of a greedy rollout from the task's initial state for the task's
``greedy_steps`` (500 for the crawler, 2000 for the LQR), through the task's batched trials, with the
task's randomness drawn from the seed's evaluation stream (``npgpe.training.trial_generators``). "Greedy"
here is SB3's deterministic action (the mean of PPO's Gaussian, SAC's squashed mean), since a PPO or SAC
policy is a neural network, not the paper's controller ψ(s, w). Writes one JSON with every cell.

``--bench DIR --runs N`` runs the leaderboard's protocol instead (docs/LEADERBOARD.md) and writes a bench
directory that ``npgpe bench --report BENCH DIR`` reads beside the other methods': run k of N is seeded
from the k-th child of ``SeedSequence(npgpe.bench.HELD_OUT_SEED)``, as trial k of a bench cell; the
episode is the whole budget (``max_episode_steps`` = ``--steps``: the robot is never reset, as for every
method); *final* is the mean training reward over the last 10 % of the budget's agent steps and *greedy*
the deterministic policy over ``npgpe.bench.GREEDY_STEPS`` steps from the initial state with trial k's
evaluation stream; the learning curve is the training reward per window of steps / 100. With
``--split-runs N``, a cell whose runs split (as ``npgpe bench --split-runs`` decides) gets N runs.

``--tune DIR [--runs 4]`` tunes the learning rate by the rule every other method's tuning follows
(``npgpe bench --tune``: nine grid points x 4 runs x the budget on ``npgpe.bench.TUNING_SEED``, then the
same extension rounds toward an edge, the choice the best lower quartile of the runs' final average
reward): nine rates a quarter decade apart around SB3's default 3e-4 (3e-5 ... 3e-3), written to
DIR/hparams.json (``--reduced``: three, 9.49e-5, 3e-4 and 9.49e-4, extended in half decades; the table
says ``reduced``; ``--around TABLE``: the three rates half a decade apart around each entry's rate in TABLE, a
tuning at another budget, as ``npgpe bench --tune --hparams`` tunes the step around it; labelled reduced
as well); ``--bench DIR --tuned TUNE_DIR/hparams.json`` then
runs the held-out cells with it. Both resume: a finished cell is read back, not rerun.

``--implementation sbx`` runs SBX's SAC or PPO (the JAX port of SB3, the same defaults, one XLA thread per
process) under ``--bench`` or ``--tune``, in cells of their own (``TASK-sac-sbx-...``, ``implementation``
in result.json); tools/bench_sac.py measures its speed and checks that it learns as SB3's does.

``--record PATH`` writes the training of each cell to a rerun recording (``npgpe.sb3.RecordingCallback``:
the joint, reward and 3-D streams of an NPGPE run), ``npgpe replay PATH`` opens it: PATH itself for one
cell, else ``<stem>-<task>-<algo>-seed<seed>.rrd`` beside it for each.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import gymnasium as gym
import numpy as np

import tasks
from npgpe.experiments import bench, tuning
from npgpe.integrations import gymnasium as envs
from npgpe.integrations.llvm import keep_triton_out
from npgpe.training import final_tail_start, trial_generators
from npgpe.training import writer_lock
from npgpe.training.rundir import RESULT, write_curves, write_json

ALGORITHMS = ("ppo", "sac")
#: Where an algorithm's code comes from: SB3 itself (torch), or SBX, its JAX port with the same defaults
#: (``pip install sbx-rl``; docs/LEADERBOARD.md, "Cost", measures SAC in both).
IMPLEMENTATIONS = ("sb3", "sbx")
#: One XLA thread per process, as ``torch.set_num_threads(1)`` for SB3; read by JAX when it is first imported.
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def method_name(algorithm: str, implementation: str = "sb3") -> str:
    """The bench's name for ``algorithm`` in ``implementation``: "sac" for SB3's, "sac-sbx" for SBX's, so that
    both can stand in one bench directory and its report."""
    return algorithm if implementation == "sb3" else f"{algorithm}-{implementation}"


def algorithm_class(algorithm: str, implementation: str = "sb3"):
    """The model class of ``algorithm`` ("ppo", "sac") in ``implementation`` ("sb3", "sbx")."""
    if implementation == "sbx":
        import os

        os.environ.setdefault("XLA_FLAGS", XLA_ONE_THREAD)  # no effect once jax is imported
        import sbx

        return {"ppo": sbx.PPO, "sac": sbx.SAC}[algorithm]
    import stable_baselines3

    return {"ppo": stable_baselines3.PPO, "sac": stable_baselines3.SAC}[algorithm]


def greedy_rollout(model, task: str, seed: int, steps: int | None = None, rngs=None) -> tuple[float, float]:
    """(mean reward per step, fraction of action components at the action space's bounds) of SB3 ``model``'s
    deterministic policy from the initial state (see above). SB3's ``predict`` clips a Gaussian policy's
    action to the bounds, so the fraction says how bang-bang the greedy policy is."""
    steps = tasks.get(task).greedy_steps if steps is None else steps
    batch = tasks.make_trials(task, rngs if rngs is not None else trial_generators(seed, [0], 1)["eval"])
    low, high = model.action_space.low, model.action_space.high
    total, at_bounds = 0.0, 0
    for _ in range(steps):
        action, _ = model.predict(np.asarray(batch.observe(), dtype=np.float32), deterministic=True)
        at_bounds += int(np.count_nonzero((action <= low) | (action >= high)))
        total += float(batch.step(np.asarray(action, dtype=np.float64))[0])
    return total / steps, at_bounds / (steps * low.size)


def greedy_reward_per_step(model, task: str, seed: int, steps: int | None = None) -> float:
    """Mean reward per step of SB3 ``model``'s deterministic policy from the initial state (see above)."""
    return greedy_rollout(model, task, seed, steps)[0]


def train_cell(task: str, algorithm: str, seed: int, steps: int, hparams: dict, torch_threads: int = 1,
               record: Path | None = None) -> dict:
    """One SB3 run: train ``steps`` agent steps (recorded to ``record`` when given), then the greedy score."""
    keep_triton_out()  # Mesa's LLVM and triton's in one process segfault (npgpe/integrations/llvm.py)
    import torch

    # SB3's small MLPs: one thread beat OpenMP's two on a shared two-core machine (a 256 x 256 layer's
    # forward and backward pass: 2.8 ms against 11.8 ms)
    torch.set_num_threads(torch_threads)

    cls = algorithm_class(algorithm)
    env = gym.make(envs.env_id(task))
    started = time.perf_counter()
    model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **hparams)
    callback = None
    if record is not None:
        from npgpe.integrations.sb3 import RecordingCallback

        callback = RecordingCallback(record, recording_id=f"sb3-{task}-{algorithm}-seed{seed}")
    model.learn(total_timesteps=steps, callback=callback)
    trained = time.perf_counter() - started
    score, at_bounds = greedy_rollout(model, task, seed)
    env.close()
    # SB3 ends learn() at a whole rollout (PPO: a multiple of n_steps), so it may take more than asked
    cell = {"task": task, "algorithm": algorithm, "seed": seed, "steps": steps,
            "agent_steps_taken": int(model.num_timesteps), "hparams": hparams,
            "greedy_average_reward": score, "greedy_actions_at_bounds": at_bounds, "train_seconds": trained}
    if record is not None:
        cell["recording"] = str(record)
    return cell


def _reward_logger(steps: int):
    """A callback keeping the training reward of each of the first ``steps`` agent steps (one env)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class RewardLog(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rewards, self.taken = np.zeros(steps), 0

        def _on_step(self) -> bool:
            if self.taken < steps:
                self.rewards[self.taken] = float(np.asarray(self.locals["rewards"]).ravel()[0])
            self.taken += 1
            return True

    return RewardLog()


def bench_run(task: str, algorithm: str, k: int, runs: int, steps: int, hparams: dict,
              torch_threads: int = 1, seed_root: int = bench.HELD_OUT_SEED, implementation: str = "sb3") -> dict:
    """Run k of ``runs`` under the leaderboard's protocol (module docstring): final, greedy, window curve,
    the CPU seconds of its training. ``seed_root`` is the bench cell's seed: the held-out seed, or the tuning
    seed for ``--tune``. A run whose policy turns non-finite (SB3's distributions then refuse it) stops there
    with NaN scores, as a diverged trial of any method: the report counts it as the worst score."""
    keep_triton_out()  # Mesa's LLVM and triton's in one process segfault (npgpe/integrations/llvm.py)
    import torch

    torch.set_num_threads(torch_threads)
    child = np.random.SeedSequence(seed_root).spawn(runs)[k]
    seed = int(child.generate_state(1)[0] % 2 ** 31)
    cls = algorithm_class(algorithm, implementation)
    env = gym.make(envs.env_id(task), max_episode_steps=steps)
    started, cpu_started = time.perf_counter(), time.process_time()
    model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **hparams)
    log = _reward_logger(steps)
    stopped = ""
    try:
        model.learn(total_timesteps=steps, callback=log)
    except ValueError as error:
        if _finite_policy(model):
            raise
        stopped = f"run {k}: {algorithm}'s policy turned non-finite at agent step {log.taken} " \
                  f"({str(error).splitlines()[0][:120]})"
    trained, train_cpu = time.perf_counter() - started, time.process_time() - cpu_started
    env.close()
    if not stopped and not _finite_policy(model):  # the update after the last step did it
        stopped = f"run {k}: {algorithm}'s policy turned non-finite in its last update"
    if not stopped and not np.isfinite(log.rewards).all():
        stopped = f"run {k}: a non-finite reward"
    if not stopped and log.taken < steps:
        raise RuntimeError(f"{algorithm} took {log.taken} agent steps, fewer than the budget {steps}")
    rewards = log.rewards.copy()
    if stopped:
        rewards[min(log.taken, steps):] = np.nan
        greedy = math.nan
    else:
        greedy, _ = greedy_rollout(model, task, seed, bench.GREEDY_STEPS,
                                   rngs=trial_generators(seed_root, [k], runs)["eval"])
    window = max(1, steps // 100)  # the runner's default window
    starts = np.arange(0, steps, window)
    ends = np.minimum(starts + window, steps)
    curve = np.array([rewards[a:b].mean() for a, b in zip(starts, ends)])
    tail = final_tail_start(steps)  # the final average: the last 10 % of the steps, as every method's
    final = math.nan if stopped else float(rewards[tail:].mean())  # a stopped run has no score, as any method's
    return {"final": final, "greedy": greedy, "curve": curve, "steps": ends,
            "sb3_seed": seed, "agent_steps_taken": int(model.num_timesteps), "train_seconds": trained,
            "train_cpu_seconds": train_cpu, "implementation": implementation, "stopped": stopped}


def _finite_policy(model) -> bool:
    """Whether every parameter of an SB3 model's policy is finite (True where it cannot tell: SBX)."""
    parameters = getattr(model.policy, "parameters", None)
    if not callable(parameters):
        return True
    import torch

    return all(bool(torch.isfinite(p).all()) for p in parameters())


def kept_run(cell: Path, task: str, algorithm: str, k: int, runs: int, steps: int, hparams: dict,
             torch_threads: int = 1, seed_root: int = bench.HELD_OUT_SEED, implementation: str = "sb3") -> dict:
    """:func:`bench_run`, kept in ``cell``/run-K.json as soon as it ends and read back from there when it is
    the same run (task, algorithm, budget, seed, hyper-parameters, implementation, k: run k depends on k
    alone), so that an interrupt loses at most the run in progress, not the cell."""
    key = {"task": task, "algorithm": algorithm, "steps": steps, "seed": seed_root, "hparams": hparams,
           "implementation": implementation, "k": k}
    path = cell / f"run-{k}.json"
    try:
        stored = json.loads(path.read_text())
        if stored["key"] == key:
            run = stored["run"]
            return {**run, "curve": np.array(run["curve"], dtype=float), "steps": np.array(run["steps"])}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    run = bench_run(task, algorithm, k, runs, steps, hparams, torch_threads, seed_root, implementation)
    cell.mkdir(parents=True, exist_ok=True)
    write_json(path, {"key": key, "run": {**run, "curve": run["curve"].tolist(), "steps": run["steps"].tolist()}})
    return run


def cell_name(task: str, algorithm: str, steps: int, seed_root: int = bench.HELD_OUT_SEED,
              learning_rate: float | None = None, implementation: str = "sb3") -> str:
    """A bench cell's directory name; a tuning cell's names its learning rate too, and SBX's cells say so."""
    rate = "" if learning_rate is None else f"-lr{learning_rate:.3g}"
    return f"{task}-{method_name(algorithm, implementation)}{rate}-seed{seed_root}-{steps}"


def write_bench_cell(out: Path, name: str, task: str, algorithm: str, steps: int, runs: list[dict], hparams: dict,
                     seed_root: int, implementation: str = "sb3") -> dict:
    """``out``/cells/NAME/ (curves.npz, then result.json, each written whole: a cell with its result.json
    has its curves; then the runs' own files go) and its results.csv row. ``runs``: run k at index k."""
    cell = out / "cells" / name
    cell.mkdir(parents=True, exist_ok=True)
    final = [r["final"] for r in runs]
    greedy = [r["greedy"] for r in runs]
    method = method_name(algorithm, implementation)
    stopped = [k for k, r in enumerate(runs) if r.get("stopped")]
    cpu = [r.get("train_cpu_seconds") for r in runs]
    result = {"task": task, "learner": method, "steps": steps, "trials": len(runs), "seed": seed_root,
              "hparams": hparams, "final_average_reward": float(np.mean(final)),
              "final_average_reward_per_trial": final, "greedy_average_reward": float(np.mean(greedy)),
              "greedy_average_reward_per_trial": greedy, "greedy_steps": bench.GREEDY_STEPS,
              "diverged": bool(stopped), "invalid_physics": None, "sb3_seeds": [r["sb3_seed"] for r in runs],
              "agent_steps_taken": [r["agent_steps_taken"] for r in runs],
              "wall_seconds": float(sum(r["train_seconds"] for r in runs)), "implementation": implementation}
    if stopped:  # as npgpe's result.json names the trials that stopped alone
        result.update(stopped_trials=stopped, stop_reason=runs[stopped[0]]["stopped"])
    taken = sum(r["agent_steps_taken"] for r in runs)
    if all(c is not None for c in cpu):  # the compute axis: runs from before it was measured have none
        result.update(train_cpu_seconds_per_trial=cpu, train_cpu_seconds=float(sum(cpu)),
                      cpu_seconds_per_trial_step=float(sum(cpu)) / taken if taken else None)
    write_curves(cell, {"window_reward": np.array([r["curve"] for r in runs]), "steps": runs[0]["steps"]})
    write_json(cell / RESULT, result)  # last: stored_cell reads a cell as finished by it
    for kept in cell.glob("run-*.json"):  # kept_run's files: the cell holds them all now
        kept.unlink()
    record_rows(out, [(name, result)])
    return result


ROW_FIELDS = ["task", "learner", "steps", "trials", "status", "reason", "final_average_reward",
              "greedy_average_reward", "run_dir"]


def record_rows(out: Path, cells: list[tuple[str, dict]], drop=lambda run_dir: False) -> None:
    """results.csv, rewritten whole (atomically) with a row for each (name, result) of ``cells`` and without
    the rows whose run_dir ``drop`` names; the other rows as they were."""
    import csv
    import io

    from npgpe.training.rundir import atomic_write_text

    rows_file = out / "results.csv"
    ours = {f"cells/{name}" for name, _ in cells}
    rows = []
    if rows_file.exists():
        with open(rows_file, newline="") as handle:
            rows = [r for r in csv.DictReader(handle) if r["run_dir"] not in ours and not drop(r["run_dir"])]
    rows += [{"task": result["task"], "learner": result["learner"], "steps": result["steps"],
              "trials": result["trials"], "status": "done", "reason": "",
              "final_average_reward": result["final_average_reward"],
              "greedy_average_reward": result["greedy_average_reward"], "run_dir": f"cells/{name}"}
             for name, result in cells]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=ROW_FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(rows_file, text.getvalue())


def stored_cell(out: Path, name: str, runs: int, hparams: dict, implementation: str = "sb3") -> dict | None:
    """The result of cell ``name`` when ``out`` holds it finished with the same runs, hyper-parameters and
    implementation (a cell from before SBX was an option is SB3's)."""
    try:
        result = json.loads((out / "cells" / name / RESULT).read_text())
    except (OSError, ValueError):
        return None
    same = (result.get("trials"), result.get("hparams"), result.get("implementation", "sb3")) == (runs, hparams,
                                                                                                  implementation)
    return result if same else None


def run_cell(out: Path, task: str, algorithm: str, steps: int, runs: int, hparams: dict, torch_threads: int,
             seed_root: int = bench.HELD_OUT_SEED, name: str | None = None, implementation: str = "sb3") -> dict:
    """The cell's result: read back when ``out`` holds it finished (resumable), else trained and written."""
    name = name or cell_name(task, algorithm, steps, seed_root, implementation=implementation)
    result = stored_cell(out, name, runs, hparams, implementation)
    if result is None:
        trained = [kept_run(out / "cells" / name, task, algorithm, k, runs, steps, hparams, torch_threads, seed_root,
                            implementation) for k in range(runs)]
        result = write_bench_cell(out, name, task, algorithm, steps, trained, hparams, seed_root, implementation)
    else:
        record_rows(out, [(name, result)])  # its row, should an interrupt have come between the two
    return result


def split_cell(out: Path, task: str, algorithm: str, steps: int, result: dict, split_runs: int, hparams: dict,
               torch_threads: int, implementation: str = "sb3") -> dict | None:
    """``npgpe bench --split-runs`` for PPO and SAC: when the runs of the held-out cell ``result`` split
    (``npgpe.experiments.bench.splits`` on the scores normalised as the report normalises them), the cell with
    ``split_runs`` runs (its name ends ``-runsN``; the report reads the larger of the two once their first
    runs agree), else None. Run k depends on k alone, not on the cell's size (its seed is the k-th child of
    the held-out seed), so the first runs are the stored cell's, read back, and only the others train."""
    final = np.asarray(result["final_average_reward_per_trial"], dtype=float)
    if not bench.splits(bench.normalised(final, *bench.reference_levels(task))):
        return None
    name = f"{cell_name(task, algorithm, steps, implementation=implementation)}-runs{split_runs}"
    larger = stored_cell(out, name, split_runs, hparams, implementation)
    if larger is not None:
        record_rows(out, [(name, larger)])
        return larger
    n = len(final)
    with np.load(out / "cells" / cell_name(task, algorithm, steps, implementation=implementation) / "curves.npz",
                 allow_pickle=False) as saved:
        curves, windows = saved["window_reward"], saved["steps"]
    stopped, why = set(result.get("stopped_trials", [])), result.get("stop_reason") or "stopped"
    cpu = result.get("train_cpu_seconds_per_trial", [None] * n)
    first = [{"final": result["final_average_reward_per_trial"][k], "greedy": result["greedy_average_reward_per_trial"][k],
              "curve": curves[k], "steps": windows, "sb3_seed": result["sb3_seeds"][k],
              "agent_steps_taken": result["agent_steps_taken"][k], "train_seconds": result["wall_seconds"] / n,
              "train_cpu_seconds": cpu[k], "stopped": why if k in stopped else ""}
             for k in range(n)]
    more = [kept_run(out / "cells" / name, task, algorithm, k, split_runs, steps, hparams, torch_threads,
                     implementation=implementation) for k in range(n, split_runs)]
    return write_bench_cell(out, name, task, algorithm, steps, first + more, hparams, bench.HELD_OUT_SEED,
                            implementation)


def write_bench_spec(out: Path, runs: int, hparams: dict[str, dict[str, dict]], invocations: list,
                     split_runs: int | None = None, split: list[str] = (), pending: list | None = None) -> None:
    """``out``/bench.json, the spec ``npgpe bench --report`` reads; ``hparams[task][algorithm]`` as run, and
    with ``split_runs`` the cells (``TASK/METHOD at BUDGET``) that ran that many because their runs split.
    ``pending``: the [task, method, budget] of an invocation that has not ended, so that the report of a
    bench stopped midway names those with no row yet."""
    import csv

    rows = []
    if (out / "results.csv").exists():
        with open(out / "results.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
    cells = [(r["task"], r["learner"], int(r["steps"])) for r in rows] + [tuple(c) for c in pending or []]
    spec = {"tasks": list(dict.fromkeys(t for t, _, _ in cells)),
            "methods": list(dict.fromkeys(m for _, m, _ in cells)),
            "budgets": sorted({b for _, _, b in cells}), "runs": runs, "seed": bench.HELD_OUT_SEED,
            "greedy_steps": bench.GREEDY_STEPS,
            "hparams": {t: {a: h for a, h in algos.items() if h}
                        for t, algos in _merged(out / bench.BENCH_FILE, "hparams", hparams).items() if any(algos.values())},
            "invocations": invocations}
    if split_runs:
        spec.update(split_runs=split_runs, split=list(split))
    if pending:
        spec["pending"] = [list(c) for c in pending]
    write_json(out / bench.BENCH_FILE, spec)


#: The learning-rate axis of ``--tune``: nine points, a quarter decade apart, a decade either side of SB3's
#: default (3e-4 for PPO and SAC), then the leaderboard's extension rounds toward an edge and its choice
#: (npgpe.experiments.tuning: the lower quartile of the runs' final average reward), with the bound
#: two decades either side of the default. The other methods' 3 × 3 grids have nine points as well,
#: spread over two hyper-parameters; here all nine go to the one that matters most.
SB3_LEARNING_RATE = 3e-4
LEARNING_RATES = tuning.Axis("learning_rate", SB3_LEARNING_RATE, 10 ** 0.25, SB3_LEARNING_RATE * 1e-2,
                             SB3_LEARNING_RATE * 1e2, steps=tuple(range(-4, 5)), digits=3)
#: ``--tune --reduced``, for where nine points cost too much (SAC: ~30 gradient steps per second on one
#: core): three rates half a decade apart, the even points of the axis above (the same cells), and the same
#: extension rounds in half-decade steps. Rows tuned so are labelled reduced in the table.
REDUCED_RATES = tuning.Axis("learning_rate", SB3_LEARNING_RATE, 10 ** 0.5, SB3_LEARNING_RATE * 1e-2,
                            SB3_LEARNING_RATE * 1e2, digits=3)


def learning_rates(reduced: bool = False) -> list[float]:
    return list((REDUCED_RATES if reduced else LEARNING_RATES).values)


def rate_axis(reduced: bool = False, around: float | None = None) -> tuning.Axis:
    """The learning-rate axis: nine rates, three (``reduced``), or with ``around`` (a rate chosen at another
    budget) the reduced grid of ``npgpe bench --tune --hparams``: that rate × 10^{−½, 0, ½}, within the
    same bounds."""
    if around is None:
        return REDUCED_RATES if reduced else LEARNING_RATES
    return tuning.Axis("learning_rate", around, 10 ** 0.5, REDUCED_RATES.low, REDUCED_RATES.high, digits=3)


def tune(out: Path, task_names: list[str], algorithms: list[str], steps: int, runs: int, hparams: dict,
         torch_threads: int, implementation: str = "sb3", reduced: bool = False,
         around: dict | None = None, around_source: str | None = None) -> dict:
    """The learning-rate tuning on the tuning seed (resumable, one cell per grid point), and its table:
    for each task and algorithm the rate with the highest lower quartile of its runs' final average
    reward after the nine rates (``reduced``: the three of :data:`REDUCED_RATES`; ``around``, task →
    method → hyper-parameters chosen at another budget: the three around its rate, :func:`rate_axis`) and
    ``tuning.ROUNDS`` extension rounds (the rule of ``npgpe bench --tune``), written to ``out``/hparams.json
    in ``npgpe bench --hparams``' format."""
    reduced = reduced or around is not None
    table: dict[str, dict] = {}
    for task in task_names:
        for algorithm in algorithms:
            centre = None if around is None else \
                around.get(task, {}).get(method_name(algorithm, implementation), {}).get("learning_rate",
                                                                                          SB3_LEARNING_RATE)
            axis = rate_axis(reduced, centre)
            results: dict[float, dict] = {}

            def run(rate):
                point = {**hparams, "learning_rate": rate}
                name = cell_name(task, algorithm, steps, bench.TUNING_SEED, rate, implementation)
                result = run_cell(out, task, algorithm, steps, runs, point, torch_threads, bench.TUNING_SEED, name,
                                  implementation)
                results[rate] = result
                print(f"{task:>8} {algorithm} learning_rate {rate:<8g}: final {result['final_average_reward']:+.5f}, "
                      f"greedy {result['greedy_average_reward']:+.5f} over {runs} runs", flush=True)

            for rate in axis.values:
                if axis.contains(rate):  # the reduced grid around a rate near a bound: the points within it
                    run(rate)
            for round_ in range(tuning.ROUNDS + 1):  # npgpe bench --tune's extension, on this one axis
                rates = list(results)
                # a point is a choice with one run scored; where every run of every point stopped (NaN), the
                # smallest rate, and the rounds look below it, as npgpe bench --tune looks beyond the longest run
                points = [{"scores": results[r]["final_average_reward_per_trial"],
                           "eligible": bool(np.isfinite(results[r]["final_average_reward_per_trial"]).any())}
                          for r in rates]
                chosen = tuning.select(points)
                best = min(rates) if chosen is None else rates[chosen]
                missing, status = tuning.extend([axis], {"learning_rate": best},
                                                [{"learning_rate": r} for r in rates])
                if not missing or round_ == tuning.ROUNDS:
                    break
                for point in missing:
                    run(point["learning_rate"])
            state = "edge: rounds" if status["learning_rate"] == "edge" else status["learning_rate"]
            table.setdefault(task, {})[method_name(algorithm, implementation)] = {
                "hparams": {**hparams, "learning_rate": best},
                "tuning_final_lower_quartile": None if chosen is None else tuning.lower_quartiles(points)[chosen],
                **({"all_diverged": True} if chosen is None else {}),
                "tuning_final_average_reward": results[best]["final_average_reward"],
                "axes": {"learning_rate": state},
                "source": f"tools/sb3_baselines.py --tune"
                          + (f" --around {around_source}" if around is not None else " --reduced" if reduced else "")
                          + f" --implementation {implementation}: best lower quartile of the final average reward of "
                          f"{len(results)} learning rates x {runs} runs x {steps} steps on seed {bench.TUNING_SEED}",
                "implementation": implementation, "reduced": reduced,
                **({"around": {"learning_rate": centre, "from": around_source}} if around is not None else {}),
                "grid": {f"{rate:g}": r["final_average_reward"] for rate, r in results.items()}}
    doc = {"description": "Learning rates of Stable-Baselines3's algorithms per task, chosen by "
                          "tools/sb3_baselines.py --tune with the leaderboard's tuning rule (docs/LEADERBOARD.md); "
                          "'tuning' is the last invocation's, each entry's 'source' says how it was tuned",
           "tuning": {"seed": bench.TUNING_SEED, "budget": steps, "trials": runs,
                      "learning_rates": learning_rates(reduced) if around is None else "around each entry's",
                      "reduced": reduced, "rounds": tuning.ROUNDS, "quantile": tuning.QUANTILE,
                      **({"around": around_source} if around is not None else {})},
           "tasks": _merged(out / bench.TUNE_FILE, "tasks", table)}
    write_json(out / bench.TUNE_FILE, doc)
    return doc


def _merged(path: Path, key: str, new: dict[str, dict]) -> dict[str, dict]:
    """``path``'s ``key`` table (task → method → entry) updated with ``new``: an invocation for some methods
    keeps the others' entries (a missing or unreadable file keeps nothing)."""
    try:
        stored = json.loads(path.read_text()).get(key, {})
    except (OSError, ValueError, AttributeError):
        stored = {}
    merged = {task: dict(methods) for task, methods in stored.items() if isinstance(methods, dict)}
    for task, methods in new.items():
        merged.setdefault(task, {}).update(methods)
    return merged


def recording_path(record: Path, task: str, algorithm: str, seed: int, cells: int) -> Path:
    """``record`` for a single cell, else one file per cell beside it."""
    if cells == 1:
        return record
    return record.with_name(f"{record.stem}-{task}-{algorithm}-seed{seed}{record.suffix or '.rrd'}")


def score_saved(path: Path, task: str, algorithm: str, seeds: list[int], steps: int | None, out: Path) -> int:
    """``greedy_rollout`` of the SB3 model saved at ``path`` for each seed, written to ``out``."""
    cls = algorithm_class(algorithm)
    try:
        model = cls.load(path, device="cpu")
    except (OSError, ValueError) as error:
        print(f"error: cannot load {path} as a {algorithm} model: {error}", file=sys.stderr)
        return 2
    rows = []
    for seed in seeds:
        score, at_bounds = greedy_rollout(model, task, seed, steps)
        rows.append({"task": task, "algorithm": algorithm, "seed": seed, "model": str(path),
                     "greedy_steps": tasks.get(task).greedy_steps if steps is None else steps,
                     "greedy_average_reward": score, "greedy_actions_at_bounds": at_bounds})
        print(f"{task:>8} {algorithm} seed {seed}: greedy reward per step {score:+.4f}, "
              f"{at_bounds:.2f} of the action components at the bounds")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, {"scores": rows})
    return 0


def _hparam(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--hparams takes KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["crawler", "lqr"])
    parser.add_argument("--algos", nargs="+", default=list(ALGORITHMS))
    parser.add_argument("--steps", type=int, default=20_000, help="agent steps per run (the leaderboard's 20 000)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(20)))
    parser.add_argument("--hparams", type=_hparam, nargs="*", default=[], help="SB3 keyword arguments, KEY=VALUE")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch's CPU threads per run")
    parser.add_argument("--implementation", choices=IMPLEMENTATIONS, default="sb3",
                        help="with --bench and --tune: SB3 itself, or SBX, its JAX port (pip install sbx-rl; one XLA "
                             "thread per process)")
    parser.add_argument("--json", type=Path, default=None, help="default docs/results/sb3_baselines.json")
    parser.add_argument("--record", type=Path, metavar="PATH", help="rerun recording(s) of the training (.rrd)")
    parser.add_argument("--bench", type=Path, metavar="DIR", help="the leaderboard's protocol, into this bench directory")
    parser.add_argument("--runs", type=int, default=None,
                        help="with --bench: runs per task and algorithm (20); with --tune: runs per grid point (4)")
    parser.add_argument("--tune", type=Path, metavar="DIR",
                        help="tune the learning rate on the leaderboard's tuning seed, into this directory")
    parser.add_argument("--reduced", action="store_true",
                        help="with --tune: three learning rates half a decade apart instead of nine (labelled reduced)")
    parser.add_argument("--around", type=Path, metavar="FILE",
                        help="with --tune: the three rates half a decade apart around each task's and algorithm's "
                             "rate in FILE (a --tune's hparams.json at another budget; labelled reduced)")
    parser.add_argument("--split-runs", type=int, default=None, metavar="N",
                        help="with --bench: N runs for a cell whose runs split, as npgpe bench --split-runs")
    parser.add_argument("--tuned", type=Path, metavar="FILE",
                        help="with --bench: per-task hyper-parameters from a --tune's hparams.json")
    parser.add_argument("--score", type=Path, metavar="MODEL",
                        help="score a saved SB3 model (model.save) of the one --algos on the one --tasks for each "
                             "--seeds, without training; writes --json")
    parser.add_argument("--greedy-steps", type=int, default=None,
                        help="with --score: steps of the greedy rollout (default: the task's greedy_steps)")
    args = parser.parse_args(argv)
    for name in args.tasks:
        if name not in tasks.names():
            print(f"error: unknown task {name!r}; known: {', '.join(tasks.names())}", file=sys.stderr)
            return 2
    for name in args.algos:
        if name not in ALGORITHMS:
            print(f"error: unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}", file=sys.stderr)
            return 2
    if args.steps < 1 or args.torch_threads < 1:
        print(f"error: --steps and --torch-threads must be positive, got {args.steps} and {args.torch_threads}",
              file=sys.stderr)
        return 2
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print('error: stable-baselines3 is not installed: pip install -e ".[baselines]" '
              "--extra-index-url https://download.pytorch.org/whl/cpu", file=sys.stderr)
        return 2
    if args.implementation == "sbx":
        if args.bench is None and args.tune is None:
            print("error: --implementation sbx goes with --bench or --tune", file=sys.stderr)
            return 2
        import importlib.util

        if importlib.util.find_spec("sbx") is None:  # found, not imported: JAX reads XLA_FLAGS at its import
            print("error: --implementation sbx needs SBX: pip install sbx-rl", file=sys.stderr)
            return 2
    if args.record is not None and args.record.suffix != ".rrd":
        print(f"error: --record must name an .rrd file, got {args.record}", file=sys.stderr)
        return 2
    hparams = dict(args.hparams)
    if args.bench is not None and args.tune is not None:
        print("error: --bench and --tune go in separate runs (--bench DIR --tuned TUNE_DIR/hparams.json)",
              file=sys.stderr)
        return 2
    if (args.bench is not None or args.tune is not None) and (args.record is not None or (args.runs or 1) < 1):
        print("error: --bench and --tune take a positive --runs and no --record", file=sys.stderr)
        return 2
    if (args.reduced or args.around is not None) and args.tune is None:
        print(f"error: {'--reduced' if args.reduced else '--around'} goes with --tune", file=sys.stderr)
        return 2
    around = None
    if args.around is not None:
        try:
            around = bench.load_hparams(args.around)
        except ValueError as error:
            print(f"error: {str(error).replace('--hparams', '--around', 1)}", file=sys.stderr)
            return 2
        bad = [f"{t}/{m}: {h['learning_rate']!r}" for t, ms in around.items() for m, h in ms.items()
               if "learning_rate" in h and not (isinstance(h["learning_rate"], (int, float))
                                                 and not isinstance(h["learning_rate"], bool)
                                                 and REDUCED_RATES.contains(h["learning_rate"]))]
        if bad:
            print(f"error: --around {args.around}: learning rates outside [{REDUCED_RATES.low:g}, "
                  f"{REDUCED_RATES.high:g}]: {', '.join(bad)}", file=sys.stderr)
            return 2
    if args.tuned is not None and args.bench is None:
        print("error: --tuned goes with --bench", file=sys.stderr)
        return 2
    if args.split_runs is not None and (args.bench is None or args.split_runs <= (args.runs or 20)):
        print(f"error: --split-runs goes with --bench and must be above its --runs ({args.runs or 20}), got "
              f"{args.split_runs}", file=sys.stderr)
        return 2
    if args.score is not None:
        if len(args.tasks) != 1 or len(args.algos) != 1 or args.bench is not None or args.tune is not None \
                or args.json is None:
            print("error: --score takes one --tasks, one --algos and a --json, and no --bench or --tune",
                  file=sys.stderr)
            return 2
        if args.greedy_steps is not None and args.greedy_steps < 1:
            print(f"error: --greedy-steps must be positive, got {args.greedy_steps}", file=sys.stderr)
            return 2
        return score_saved(args.score, args.tasks[0], args.algos[0], args.seeds, args.greedy_steps, args.json)
    if args.tune is not None:
        args.tune.mkdir(parents=True, exist_ok=True)
        try:
            with writer_lock.held(args.tune):  # one writer, as for npgpe bench's directories
                tune(args.tune, args.tasks, args.algos, args.steps, args.runs or 4, hparams, args.torch_threads,
                     args.implementation, args.reduced, around, None if around is None else str(args.around))
        except writer_lock.DirectoryBusy as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        return 0
    if args.bench is not None:
        runs = args.runs or 20
        try:
            tuned = {} if args.tuned is None else bench.load_hparams(args.tuned)
        except ValueError as error:
            print(f"error: {str(error).replace('--hparams', '--tuned', 1)}", file=sys.stderr)
            return 2
        missing = [f"{t}/{method_name(a, args.implementation)}" for t in args.tasks for a in args.algos
                   if args.tuned is not None and method_name(a, args.implementation) not in tuned.get(t, {})]
        if missing and "learning_rate" not in hparams:  # a held-out cell would run SB3's default rate unsaid
            print(f"error: --tuned {args.tuned} has no entry for {', '.join(missing)} (tune it, or give "
                  f"--hparams learning_rate=...)", file=sys.stderr)
            return 2
        args.bench.mkdir(parents=True, exist_ok=True)
        try:
            with writer_lock.held(args.bench):  # one writer, as for npgpe bench's directories
                bench_cells(args, runs, tuned, hparams)
        except writer_lock.DirectoryBusy as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        return 0
    return train_cells(args, hparams)


def bench_cells(args, runs: int, tuned, hparams) -> None:
    """The --bench cells, into args.bench (held by the caller); with --split-runs, once every first cell is
    done (as npgpe bench), each whose runs split gets that many. A larger cell that this invocation does not
    confirm (its cell no longer splits, or ran under other hyper-parameters, or no --split-runs) leaves the
    tables: results.csv and bench.json hold what the cells now are."""
    started = time.perf_counter()
    spec_file = args.bench / bench.BENCH_FILE
    previous = json.loads(spec_file.read_text()) if spec_file.exists() else {}
    used: dict[str, dict[str, dict]] = {}
    done = []
    pending = [[t, method_name(a, args.implementation), args.steps] for t in args.tasks for a in args.algos]
    for task in args.tasks:
        for algorithm in args.algos:
            method = method_name(algorithm, args.implementation)  # a --tuned table's entries are by method
            point = {**tuned.get(task, {}).get(method, {}), **hparams}
            # the spec before each cell: a report of this bench, stopped here, reads the cells so far
            write_bench_spec(args.bench, runs, used, previous.get("invocations", []),
                             previous.get("split_runs"), previous.get("split", []), pending)
            used.setdefault(task, {})[method] = point
            result = run_cell(args.bench, task, algorithm, args.steps, runs, point, args.torch_threads,
                              implementation=args.implementation)
            done.append((task, algorithm, method, point, result))
            _report_cell(task, method, result, args.steps)
    handled = {f"{task}/{method} at {args.steps}" for task, _, method, _, _ in done}
    split = [key for key in previous.get("split", []) if key not in handled]
    split_runs = args.split_runs or (previous.get("split_runs") if split else None)
    write_bench_spec(args.bench, runs, used, [*previous.get("invocations", []), {
        "wall_seconds": time.perf_counter() - started, "tool": "sb3_baselines.py"}], split_runs, split)
    for task, algorithm, method, point, result in done:
        larger = split_cell(args.bench, task, algorithm, args.steps, result, args.split_runs, point,
                            args.torch_threads, args.implementation) if args.split_runs else None
        base = f"cells/{cell_name(task, algorithm, args.steps, implementation=args.implementation)}-runs"
        keep = f"{base}{args.split_runs}" if larger is not None else None
        record_rows(args.bench, [], drop=lambda run_dir, base=base, keep=keep: run_dir.startswith(base)
                    and run_dir != keep)
        if larger is not None:
            split.append(f"{task}/{method} at {args.steps}")
            _report_cell(task, method, larger, args.steps)
        write_bench_spec(args.bench, runs, used, [*previous.get("invocations", []), {
            "wall_seconds": time.perf_counter() - started, "tool": "sb3_baselines.py"}], split_runs, split)


def _report_cell(task: str, method: str, result: dict, steps: int) -> None:
    print(f"{task:>8} {method}: final {result['final_average_reward']:+.5f}, greedy "
          f"{result['greedy_average_reward']:+.5f} per step over {result['trials']} runs, {steps} steps")


def train_cells(args, hparams) -> int:
    """One run per task, algorithm and seed, scored greedily, into args.json."""
    n_cells = len(args.tasks) * len(args.algos) * len(args.seeds)
    cells = []
    for task in args.tasks:
        for algorithm in args.algos:
            scores = []
            for seed in args.seeds:
                record = None if args.record is None else recording_path(args.record, task, algorithm, seed, n_cells)
                cell = train_cell(task, algorithm, seed, args.steps, hparams, args.torch_threads, record)
                cells.append(cell)
                scores.append(cell["greedy_average_reward"])
            spread = statistics.stdev(scores) if len(scores) > 1 else 0.0
            print(f"{task:>8} {algorithm}: greedy reward per step {statistics.mean(scores):+.4f} ± {spread:.4f} "
                  f"over {len(scores)} seeds, {args.steps} steps each")
    import stable_baselines3
    import torch

    args.json = args.json or Path("docs/results/sb3_baselines.json")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, {"cells": cells, "versions": {"stable_baselines3": stable_baselines3.__version__,
                                                        "torch": torch.__version__}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
