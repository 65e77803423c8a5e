"""Throughput of the gymnasium suite's batched trials, side by side in one run: a bare ``mj_step``
loop of the same model (frame_skip steps per agent step, random controls), gymnasium's
``SyncVectorEnv`` of K environments, ``tasks.gym.GymTrials`` of K trials, and one whole training
step of ARS and NPG(w) (``npgpe.train``: learner, normaliser, curve and episode ends included).

Agent-steps per second (K trials × steps / seconds), the median of ``--repeats`` timings, each kind
timed in turn within one repeat, so that the machine's load falls on all of them alike.

    python tools/bench_suite_throughput.py --tasks swimmer,hopper --trials 1,10 --steps 2000 --out docs/results/throughput_suite.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import gymnasium as gym
import mujoco as mj

import npgpe
import tasks
from npgpe.cli.common import Parser, UsageError
from npgpe.training.rundir import write_json


def bare_physics(env_id: str, K: int, steps: int) -> float:
    """K MjData of the environment's model stepped frame_skip substeps per agent step, random ctrl."""
    env = gym.make(env_id).unwrapped
    model, skip = env.model, env.frame_skip
    datas = [mj.MjData(model) for _ in range(K)]
    controls = np.random.default_rng(0).uniform(-1, 1, size=(steps, K, model.nu))
    started = time.perf_counter()
    for t in range(steps):
        for k, data in enumerate(datas):
            data.ctrl[:] = controls[t, k]
            mj.mj_step(model, data, nstep=skip)
    return K * steps / (time.perf_counter() - started)


def sync_vector_env(env_id: str, K: int, steps: int) -> float:
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(K)])
    envs.reset(seed=list(range(K)))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, *envs.action_space.shape))
    started = time.perf_counter()
    for t in range(steps):
        envs.step(actions[t])
    seconds = time.perf_counter() - started
    envs.close()
    return K * steps / seconds


def gym_trials(env_id: str, K: int, steps: int) -> float:
    batch = tasks.gym.GymTrials([np.random.default_rng(k) for k in range(K)], env_id)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, K, batch.commands.shape[1]))
    started = time.perf_counter()
    for t in range(steps):
        batch.step(actions[t])
    return K * steps / (time.perf_counter() - started)


def training(task: str, learner: str, K: int, steps: int) -> float:
    result = npgpe.train({"task": task, "learner": learner, "steps": steps, "trials": K, "seed": 0, "workers": 1,
                          "greedy_steps": 0})
    return result["trial_steps_per_second"]


KINDS = {"bare mj_step": bare_physics, "SyncVectorEnv": sync_vector_env, "GymTrials": gym_trials}
LEARNERS = ("ars", "npg-w")


def main(argv=None) -> int:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="swimmer,hopper,halfcheetah,walker2d,ant,humanoid")
    parser.add_argument("--trials", default="1,10", help="K values, comma-separated")
    parser.add_argument("--steps", type=int, default=2000, help="agent steps per timing")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--learners", default=",".join(LEARNERS), help="learners whose training step is timed")
    parser.add_argument("--out", type=Path, required=True)
    try:
        args = parser.parse_args(argv)
        names = [n for n in args.tasks.split(",") if n]
        for name in names:
            if name not in tasks.gym.SUITE:
                raise UsageError(f"--tasks: {name!r} is not a suite task ({', '.join(tasks.gym.SUITE)})")
        trials = [int(k) for k in args.trials.split(",")]
        if args.steps < 1 or args.repeats < 1 or any(k < 1 for k in trials):
            raise UsageError("--steps, --repeats and --trials must be positive")
    except (UsageError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    # resumable: rows already in --out (same task, K and steps) are kept, the others appended one by one
    rows = json.loads(args.out.read_text())["rows"] if args.out.exists() else []
    done = {(row["task"], row["trials"], row["steps"]) for row in rows}
    for name in names:
        env_id = tasks.gym.SUITE[name]
        for K in trials:
            if (name, K, args.steps) in done:
                continue
            times: dict[str, list[float]] = {}
            for _ in range(args.repeats):
                for kind, timer in KINDS.items():
                    times.setdefault(kind, []).append(timer(env_id, K, args.steps))
                for learner in [name for name in args.learners.split(",") if name]:
                    times.setdefault(f"train {learner}", []).append(training(name, learner, K, args.steps))
            row = {"task": name, "env_id": env_id, "trials": K, "steps": args.steps,
                   "agent_steps_per_second": {kind: float(np.median(v)) for kind, v in times.items()},
                   "all": times}
            base = row["agent_steps_per_second"]["bare mj_step"]
            row["ratio_to_bare"] = {kind: v / base for kind, v in row["agent_steps_per_second"].items()}
            rates = row["agent_steps_per_second"]  # the comparison: batched trials against SyncVectorEnv
            row["gymtrials_over_syncvectorenv"] = rates["GymTrials"] / rates["SyncVectorEnv"]
            rows.append(row)
            print(f"{name} K={K}: " + ", ".join(f"{kind} {v:,.0f}/s ({row['ratio_to_bare'][kind]:.2f}x)"
                                              for kind, v in row["agent_steps_per_second"].items()), flush=True)
            row["command"] = " ".join(["python", "tools/bench_suite_throughput.py", *(argv or sys.argv[1:])])
            write_json(args.out, {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
