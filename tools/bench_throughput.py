"""Throughput of crawler training against raw physics, measured side by side in one run.

Raw physics, two ways, both with the same model and substeps, random servo targets held for one
control period, no learner: ``mujoco.rollout`` over all K trials with one thread per core (one
rollout call per agent step), and one process per core looping ``mujoco.mj_step(nstep=substeps)``
over its share of K MjData. The ratio is taken against the faster of the two. Training: ``npgpe.training.train_all`` with NPG(w), ``--workers`` = cores,
no greedy evaluation, recording off or on (trial 0, every step). Each measurement is repeated,
interleaved, and the median reported, with the ratio training / raw physics. The physical validity
check training makes after every agent step (``CrawlerTrials.check_valid``) is timed on its own beside
the batched step it follows, in one process.

    python tools/bench_throughput.py [--trials 1 10 100] [--trial-steps 100000] [--repeats 3] [--json PATH]

Each rate is also taken per CPU second (this process's threads and its finished worker processes,
set-up included), the ratio that a machine shared with other jobs leaves as it is: a process that
waits for a core spends no CPU time.

Each measurement runs max(trial_steps / K, 1000) agent steps, so small K still runs long enough
for the fixed costs (worker start, recording set-up) to be a small part.

``--gym`` measures the gymnasium environments instead, in one process each: the batched vector env
(``gym.make_vec(..., vectorization_mode="vector_entry_point")``, one call steps K crawlers), gymnasium's
``SyncVectorEnv`` of K single envs (each the dm_control task), and raw physics in the same process (a
loop of ``mj_step`` over K MjData), random actions drawn beforehand, episodes of 1000 steps with
autoreset (written to docs/results/throughput_gym.json unless --json says otherwise).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import mujoco
import numpy as np
from mujoco import rollout

from npgpe.training import RunConfig, train_all
from npgpe.training import write_json
from tasks import crawler


def raw_physics(trials: int, steps: int, threads: int) -> float:
    """Trial-steps per second of bare mujoco.rollout with held random servo targets."""
    model = crawler.load_model()
    data = mujoco.MjData(model)
    crawler.reset_data(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    states = np.tile(state, (trials, 1))
    datas = [mujoco.MjData(model) for _ in range(threads)]
    substeps = crawler.n_substeps(model)
    rng = np.random.default_rng(0)
    with rollout.Rollout(nthread=threads) as runner:
        started = time.perf_counter()
        for _ in range(steps):
            ctrl = crawler.action_to_ctrl(model, rng.random((trials, 1, model.nu)))
            out, _ = runner.rollout(model, datas, states, ctrl, nstep=substeps)
            states = out[:, -1]
        return trials * steps / (time.perf_counter() - started)


def _step_share(args) -> None:
    trials, steps, seed = args
    model = crawler.load_model()
    datas = [mujoco.MjData(model) for _ in range(trials)]
    for data in datas:
        crawler.reset_data(model, data)
    substeps = crawler.n_substeps(model)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        ctrl = crawler.action_to_ctrl(model, rng.random((trials, model.nu)))
        for k, data in enumerate(datas):
            data.ctrl[:] = ctrl[k]
            mujoco.mj_step(model, data, nstep=substeps)


def raw_processes(trials: int, steps: int, workers: int) -> float:
    """Trial-steps per second of bare mj_step loops, one process per core."""
    shares = [len(part) for part in np.array_split(np.arange(trials), workers)]
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        pool.map(_step_share, [(1, 1, 0)] * workers)  # start the workers before the clock
        started = time.perf_counter()
        pool.map(_step_share, [(share, steps, i) for i, share in enumerate(shares)])
        return trials * steps / (time.perf_counter() - started)


def training(trials: int, steps: int, workers: int, record: bool) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(task="crawler", learner="npg-w", steps=steps, trials=trials, workers=workers,
                           greedy_steps=0, record=record, record_trials=[0])
        started = time.perf_counter()
        train_all(config, Path(tmp))
        return trials * steps / (time.perf_counter() - started)


def validity_check_cost(trials: int, steps: int) -> dict[str, float]:
    """µs per agent step of ``CrawlerTrials.check_valid`` over K trials, of the ``step`` before it, and
    their ratio; random servo targets, one process."""
    batch = crawler.CrawlerTrials([np.random.default_rng(k) for k in range(trials)])
    rng = np.random.default_rng(0)
    step_seconds = check_seconds = 0.0
    for _ in range(steps):
        u = rng.random((trials, batch.model.nu))
        started = time.perf_counter()
        batch.step(u)
        stepped = time.perf_counter()
        batch.check_valid()
        check_seconds += time.perf_counter() - stepped
        step_seconds += stepped - started
    return {"check_us_per_agent_step": 1e6 * check_seconds / steps,
            "step_us_per_agent_step": 1e6 * step_seconds / steps, "check_fraction_of_step": check_seconds / step_seconds}


def cpu_seconds() -> float:
    """CPU time of this process (all its threads) and of its finished children (pool workers)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def measured(function, trials: int, steps: int, *args) -> tuple[float, float]:
    """(trial-steps per wall second as ``function`` reports it, trial-steps per CPU second of the whole call).

    The CPU figure counts set-up too (model load, worker start) and is what a shared machine's load
    does not change: a process waiting for a core uses none."""
    before = cpu_seconds()
    wall_rate = function(trials, steps, *args)
    return wall_rate, trials * steps / (cpu_seconds() - before)


def raw_one_process(trials: int, steps: int) -> float:
    """Trial-steps per second of bare mj_step loops over K MjData in this process."""
    started = time.perf_counter()
    _step_share((trials, steps, 0))
    return trials * steps / (time.perf_counter() - started)


def gym_vector(trials: int, steps: int, mode: str) -> float:
    """Trial-steps per second of a gymnasium vector env of K crawlers, ``mode`` "vector_entry_point" or "sync"."""
    import gymnasium as gym

    from npgpe.integrations import gymnasium as envs

    vector = gym.make_vec(envs.env_id("crawler"), num_envs=trials, vectorization_mode=mode)
    actions = np.random.default_rng(0).random((steps,) + vector.action_space.shape, dtype=np.float32)
    vector.reset(seed=0)
    started = time.perf_counter()
    for action in actions:
        vector.step(action)
    elapsed = time.perf_counter() - started
    vector.close()
    return trials * steps / elapsed


def gym_main(args) -> None:
    rows = []
    for trials in args.trials:
        steps = max(args.trial_steps // trials, 200)
        samples = {"raw_one_process": [], "vector_entry_point": [], "sync": []}
        for _ in range(args.repeats):  # interleaved, as above
            samples["raw_one_process"].append(raw_one_process(trials, steps))
            samples["vector_entry_point"].append(gym_vector(trials, steps, "vector_entry_point"))
            samples["sync"].append(gym_vector(trials, steps, "sync"))
        median = {k: statistics.median(v) for k, v in samples.items()}
        row = {"trials": trials, "steps": steps, "raw_one_process_trial_steps_per_s": median["raw_one_process"],
               "gym_vector_entry_point_trial_steps_per_s": median["vector_entry_point"],
               "gym_sync_vector_env_trial_steps_per_s": median["sync"],
               "ratio_vector_entry_point_to_raw": median["vector_entry_point"] / median["raw_one_process"],
               "ratio_sync_to_raw": median["sync"] / median["raw_one_process"], "samples": samples}
        rows.append(row)
        print(f"K={trials:>4}: raw physics {median['raw_one_process']:8.0f}  vector entry point "
              f"{median['vector_entry_point']:8.0f}  SyncVectorEnv {median['sync']:8.0f} trial-steps/s   "
              f"vector / raw {row['ratio_vector_entry_point_to_raw']:.2f}   sync / raw {row['ratio_sync_to_raw']:.2f}")
    import gymnasium

    json_path = args.json or Path("docs/results/throughput_gym.json")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    write_json(json_path, {"rows": rows, "versions": {"mujoco": mujoco.__version__,
                                                               "gymnasium": gymnasium.__version__}})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, nargs="+", default=[1, 10, 100])
    parser.add_argument("--trial-steps", type=int, default=100_000, help="trial-steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None,
                        help="default docs/results/throughput.json (docs/results/throughput_gym.json with --gym)")
    parser.add_argument("--gym", action="store_true", help="measure the gymnasium environments (see above)")
    args = parser.parse_args()
    if args.gym:
        return gym_main(args)
    args.json = args.json or Path("docs/results/throughput.json")
    cores = os.cpu_count() or 1
    rows = []
    for trials in args.trials:
        steps = max(args.trial_steps // trials, 1000)
        measures = {"raw_rollout": (raw_physics,), "raw_processes": (raw_processes,),
                    "train": (training, False), "train_record": (training, True)}
        samples = {key: [] for key in [*measures, *(f"{k}_cpu" for k in measures), "validity_check"]}
        workers = min(cores, trials)
        for _ in range(args.repeats):  # interleaved, so that load on the machine hits all of them alike
            for key, (function, *extra) in measures.items():
                wall_rate, cpu_rate = measured(function, trials, steps, workers, *extra)
                samples[key].append(wall_rate)
                samples[f"{key}_cpu"].append(cpu_rate)
            samples["validity_check"].append(validity_check_cost(trials, min(steps, 2000)))
        median = {k: statistics.median(v) for k, v in samples.items() if k != "validity_check"}
        check = {k: statistics.median(s[k] for s in samples["validity_check"]) for k in samples["validity_check"][0]}
        median["raw"] = max(median["raw_rollout"], median["raw_processes"])
        median["raw_cpu"] = max(median["raw_rollout_cpu"], median["raw_processes_cpu"])
        row = {"trials": trials, "steps": steps, "cores": cores,
               "raw_rollout_trial_steps_per_s": median["raw_rollout"],
               "raw_processes_trial_steps_per_s": median["raw_processes"],
               "raw_physics_trial_steps_per_s": median["raw"],
               "training_trial_steps_per_s": median["train"],
               "training_recorded_trial_steps_per_s": median["train_record"],
               "ratio_training_to_raw": median["train"] / median["raw"],
               "raw_physics_trial_steps_per_cpu_s": median["raw_cpu"],
               "training_trial_steps_per_cpu_s": median["train_cpu"],
               "ratio_training_to_raw_cpu": median["train_cpu"] / median["raw_cpu"],
               "recording_overhead": median["train"] / median["train_record"] - 1,
               "validity_check_us_per_agent_step": check["check_us_per_agent_step"],
               "validity_check_fraction_of_step": check["check_fraction_of_step"], "samples": samples}
        rows.append(row)
        print(f"K={trials:>4}: raw rollout {median['raw_rollout']:8.0f}  raw processes {median['raw_processes']:8.0f}  train {median['train']:8.0f}  "
              f"train+record {median['train_record']:8.0f} trial-steps/s   "
              f"ratio {row['ratio_training_to_raw']:.2f} (CPU time: {row['ratio_training_to_raw_cpu']:.2f})   recording +{100 * row['recording_overhead']:.1f}%   "
              f"validity check {check['check_us_per_agent_step']:.1f} µs/step "
              f"({100 * check['check_fraction_of_step']:.1f}% of the batched step)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, {"rows": rows, "versions": {"mujoco": mujoco.__version__}})


if __name__ == "__main__":
    main()
