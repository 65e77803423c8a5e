"""Throughput of crawler training against raw physics, measured side by side in one run.

Raw physics: the same model and substeps, stepped by ``mujoco.rollout`` over all K trials with one
thread per core, the servo targets held for one control period (one rollout call per agent step),
random targets, no learner. Training: ``npgpe.runner.run`` with NPG(w), ``--workers`` = cores,
no greedy evaluation, recording off or on (trial 0, every step). Each measurement is repeated,
interleaved, and the median reported, with the ratio training / raw physics.

    python tools/bench_throughput.py [--trials 1 10 100] [--steps 300] [--repeats 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

from npgpe.runner import RunConfig, run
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


def training(trials: int, steps: int, workers: int, record: bool) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(task="crawler", agent="npg-w", steps=steps, trials=trials, workers=workers,
                           greedy_steps=0, record=record, record_trials=[0])
        started = time.perf_counter()
        run(config, Path(tmp))
        return trials * steps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, nargs="+", default=[1, 10, 100])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=Path("docs/results/throughput.json"))
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    rows = []
    for trials in args.trials:
        samples = {"raw": [], "train": [], "train_record": []}
        for _ in range(args.repeats):  # interleaved, so that load on the machine hits all three alike
            samples["raw"].append(raw_physics(trials, args.steps, min(cores, trials)))
            samples["train"].append(training(trials, args.steps, min(cores, trials), record=False))
            samples["train_record"].append(training(trials, args.steps, min(cores, trials), record=True))
        median = {k: statistics.median(v) for k, v in samples.items()}
        row = {"trials": trials, "steps": args.steps, "cores": cores,
               "raw_physics_trial_steps_per_s": median["raw"],
               "training_trial_steps_per_s": median["train"],
               "training_recorded_trial_steps_per_s": median["train_record"],
               "ratio_training_to_raw": median["train"] / median["raw"],
               "recording_overhead": median["train"] / median["train_record"] - 1, "samples": samples}
        rows.append(row)
        print(f"K={trials:>4}: raw {median['raw']:8.0f}  train {median['train']:8.0f}  "
              f"train+record {median['train_record']:8.0f} trial-steps/s   "
              f"ratio {row['ratio_training_to_raw']:.2f}   recording +{100 * row['recording_overhead']:.1f}%")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"rows": rows, "versions": {"mujoco": mujoco.__version__}}, indent=2) + "\n")


if __name__ == "__main__":
    main()
