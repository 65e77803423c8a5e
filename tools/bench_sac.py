"""SAC's training speed on a project task: Stable-Baselines3 (torch, one thread) against SBX (its JAX port,
one XLA thread), side by side.

Each repeat trains a fresh model of each implementation, in its own process, alternating A, B, A, B, ...
(so that a busy machine slows both alike), with SAC's defaults (MlpPolicy, one gradient step per agent
step, learning from step 100); the rate is the agent steps per second over the steps after ``--warmup``
(which leaves out JAX's compiles and SB3's first allocations). Medians over repeats, and the median of
the per-repeat ratios SBX / SB3. Needs ``pip install stable-baselines3 sbx-rl`` (and torch).

    python tools/bench_sac.py --task crawler --steps 1500 --warmup 500 --repeats 3 --out-json docs/results/bench_sac_crawler.json

``--agree`` checks instead that the two learn alike, so that the faster may stand in for the other: ``--runs``
runs of each, ``--steps`` agent steps at one learning rate, under the leaderboard's protocol
(tools/sb3_baselines.py ``bench_run``: run k seeded from the k-th child of the tuning seed's
SeedSequence, final and greedy average reward), alternating SB3, SBX, SB3, ... in their own processes.
Each finished run is written at once, and a rerun with the same settings skips it. The summary gives each
implementation's mean ± standard error, Welch's t of their difference (final and greedy), and the
median rate of the whole runs (agent steps per second of training, learning included).

    python tools/bench_sac.py --agree --task crawler --runs 5 --steps 20000 --learning-rate 3e-4 --out-json docs/results/sac_agreement_crawler.json
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMPLEMENTATIONS = ("sb3", "sbx")


def one_run(implementation: str, task: str, steps: int, warmup: int, seed: int) -> dict:
    """Train one SAC model in this process; the agent steps per second after ``warmup`` steps."""
    from npgpe.integrations.llvm import keep_triton_out

    keep_triton_out()  # Mesa's LLVM and triton's in one process segfault (npgpe/integrations/llvm.py)
    import gymnasium as gym
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from npgpe.integrations import gymnasium as envs

    torch.set_num_threads(1)
    if implementation == "sbx":
        import jax
        import sbx

        cls, version = sbx.SAC, {"sbx": sbx.__version__, "jax": jax.__version__}
    else:
        import stable_baselines3

        cls, version = stable_baselines3.SAC, {"stable_baselines3": stable_baselines3.__version__,
                                                "torch": torch.__version__}

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.times = []

        def _on_step(self) -> bool:
            self.times.append(time.perf_counter())
            return True

    env = gym.make(envs.env_id(task))
    model = cls("MlpPolicy", env, seed=seed, verbose=0)
    clock = Clock()
    model.learn(total_timesteps=steps, callback=clock)
    env.close()
    timed = clock.times[warmup:]
    return {"implementation": implementation, "steps": steps, "warmup": warmup, "seed": seed, "versions": version,
            "steps_per_second": (len(timed) - 1) / (timed[-1] - timed[0])}


def agree_run(implementation: str, task: str, k: int, runs: int, steps: int, learning_rate: float) -> dict:
    """Run k of ``runs`` of SAC in ``implementation``, the leaderboard's protocol on the tuning seed."""
    import sb3_baselines
    from npgpe.experiments import bench

    run = sb3_baselines.bench_run(task, "sac", k, runs, steps, {"learning_rate": learning_rate}, 1,
                                  bench.TUNING_SEED, implementation)
    return {"k": k, "runs": runs, "steps": steps, "learning_rate": learning_rate, "task": task,
            "seed_root": bench.TUNING_SEED, **{key: run[key] for key in ("implementation", "final", "greedy",
                                                                         "sb3_seed", "train_seconds")},
            "steps_per_second": steps / run["train_seconds"]}


def _python(call: str, implementation: str) -> dict:
    """``call`` (an expression of this module) in a fresh process with one thread for every library, its
    JSON result; a failure is one line naming ``implementation``."""
    import sb3_baselines

    env = {**os.environ, "XLA_FLAGS": sb3_baselines.XLA_ONE_THREAD,
           "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    code = (f"import json, sys; sys.path.insert(0, {str(ROOT / 'tools')!r}); import bench_sac; "
            f"print(json.dumps(bench_sac.{call}))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{implementation}: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else 'failed'}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _child(implementation: str, task: str, steps: int, warmup: int, seed: int) -> dict:
    return _python(f"one_run({implementation!r}, {task!r}, {steps}, {warmup}, {seed})", implementation)


def _agree_child(implementation: str, task: str, k: int, runs: int, steps: int, learning_rate: float) -> dict:
    return _python(f"agree_run({implementation!r}, {task!r}, {k}, {runs}, {steps}, {learning_rate!r})",
                   implementation)


def agreement_summary(runs: list[dict]) -> dict:
    """Each implementation's mean ± standard error of final and greedy, Welch's t of SBX − SB3, median rates."""
    from npgpe.experiments.stats import welch_t  # npgpe after torch, as everywhere in this tool

    by = {i: [r for r in runs if r["implementation"] == i] for i in IMPLEMENTATIONS}
    summary = {}
    for key in ("final", "greedy"):
        values = {i: [r[key] for r in rows] for i, rows in by.items()}
        summary[key] = {i: {"mean": statistics.mean(v), "se": statistics.stdev(v) / len(v) ** 0.5}
                        for i, v in values.items()}
        summary[key]["welch_t_sbx_minus_sb3"] = welch_t(values["sbx"], values["sb3"])
    rates = {i: statistics.median(r["steps_per_second"] for r in rows) for i, rows in by.items()}
    summary["median_steps_per_second"] = {**rates, "sbx_over_sb3": rates["sbx"] / rates["sb3"]}
    return summary


def agree(args) -> int:
    """The --agree check, resumable from --out-json (see the module docstring)."""
    settings = {"task": args.task, "runs": args.runs, "steps": args.steps, "learning_rate": args.learning_rate}
    done = []
    if args.out_json.exists():
        try:
            stored = json.loads(args.out_json.read_text())
        except ValueError as error:
            raise ValueError(f"{args.out_json} is not a JSON file this tool wrote: {error}") from None
        runs = stored.get("runs") if isinstance(stored, dict) else None
        if not (isinstance(runs, list) and all(isinstance(r, dict) and r.get("implementation") in IMPLEMENTATIONS
                                               and isinstance(r.get("k"), int) for r in runs)):
            raise ValueError(f"{args.out_json} is not an agreement check this tool wrote")
        if stored.get("settings") != settings:  # never overwrite another check's runs
            raise ValueError(f"{args.out_json} holds a check with other settings ({stored.get('settings')}); "
                             f"name another --out-json")
        done = runs
    from npgpe.training import write_json

    for k in range(args.runs):
        for implementation in IMPLEMENTATIONS:
            if any(r["implementation"] == implementation and r["k"] == k for r in done):
                continue
            done.append(_agree_child(implementation, args.task, k, args.runs, args.steps, args.learning_rate))
            print(f"{implementation} run {k}: final {done[-1]['final']:+.5f}, greedy {done[-1]['greedy']:+.5f}, "
                  f"{done[-1]['steps_per_second']:.1f} steps/s", flush=True)
            complete = len(done) == 2 * args.runs
            write_json(args.out_json, {"description": "SAC in SB3 and in SBX, learning alike? (tools/bench_sac.py "
                                                      "--agree)", "command": " ".join(sys.argv), "settings": settings,
                                       "runs": done, "summary": agreement_summary(done) if complete else None})
    print(json.dumps(agreement_summary(done)))
    return 0


def main(argv: list[str] | None = None) -> int:
    from npgpe.cli.common import Parser, UsageError

    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="crawler")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--warmup", type=int, default=None, help="the speed check's untimed steps (500)")
    parser.add_argument("--repeats", type=int, default=None, help="the speed check's repeats (3)")
    parser.add_argument("--seed", type=int, default=None, help="the speed check's first seed (0)")
    parser.add_argument("--out-json", type=Path, required=True)
    parser.add_argument("--agree", action="store_true", help="check that SB3's and SBX's SAC learn alike instead")
    parser.add_argument("--runs", type=int, default=None, help="with --agree: runs of each implementation (5)")
    parser.add_argument("--learning-rate", type=float, default=None, help="with --agree: SAC's learning rate (3e-4)")
    try:
        args = parser.parse_args(argv)
        speed, agreement = ("--warmup", "--repeats", "--seed"), ("--runs", "--learning-rate")
        given = [flag for flag in (speed if args.agree else agreement)
                 if getattr(args, flag[2:].replace("-", "_")) is not None]
        if given:  # an option the chosen check does not read is refused, not silently ignored
            raise ValueError(f"{', '.join(given)}: {'the speed check' if args.agree else '--agree'}'s, not "
                             f"{'--agree' if args.agree else 'the speed check'}'s")
        defaults = {"warmup": 500, "repeats": 3, "seed": 0, "runs": 5, "learning_rate": 3e-4}
        for key, value in defaults.items():
            if getattr(args, key) is None:
                setattr(args, key, value)
        if args.agree:
            import math

            if args.runs < 2 or args.steps <= 100 or not (math.isfinite(args.learning_rate) and args.learning_rate > 0):
                raise ValueError(f"--agree needs --runs of at least 2, --steps above SAC's first 100 and a positive "
                                 f"--learning-rate, got {args.runs}, {args.steps} and {args.learning_rate}")
            import tasks

            tasks.get(args.task)
            return agree(args)
        if not 100 < args.warmup + 10 <= args.steps:
            raise ValueError(f"--warmup must leave at least 10 timed steps of --steps and pass SAC's first 100, "
                             f"got --warmup {args.warmup}, --steps {args.steps}")
        if args.repeats < 1:
            raise ValueError(f"--repeats must be positive, got {args.repeats}")
        import tasks

        tasks.get(args.task)  # an unknown task fails here, in one line
        runs = []
        for repeat in range(args.repeats):
            for implementation in IMPLEMENTATIONS:
                runs.append(_child(implementation, args.task, args.steps, args.warmup, args.seed + repeat))
                print(f"{implementation} repeat {repeat}: {runs[-1]['steps_per_second']:.1f} steps/s", flush=True)
    except (UsageError, ValueError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    rates = {i: [r["steps_per_second"] for r in runs if r["implementation"] == i] for i in IMPLEMENTATIONS}
    summary = {i: statistics.median(v) for i, v in rates.items()}
    summary["sbx_over_sb3"] = statistics.median(b / a for a, b in zip(rates["sb3"], rates["sbx"]))
    from npgpe.training import write_json

    write_json(args.out_json, {"description": __doc__.splitlines()[0], "command": " ".join(sys.argv),
                               "task": args.task, "runs": runs, "median_steps_per_second": summary})
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
