"""SAC's training speed on a project task: Stable-Baselines3 (torch, one thread) against SBX (its JAX port,
one XLA thread), side by side.

Each repeat trains a fresh model of each implementation, in its own process, alternating A, B, A, B, ...
(so that a busy machine slows both alike), with SAC's defaults (MlpPolicy, one gradient step per agent
step, learning from step 100); the rate is the agent steps per second over the steps after ``--warmup``
(which leaves out JAX's compiles and SB3's first allocations). Medians over repeats, and the median of
the per-repeat ratios SBX / SB3. Needs ``pip install stable-baselines3 sbx-rl`` (and torch).

    python tools/bench_sac.py --task crawler --steps 1500 --warmup 500 --repeats 3 --out-json docs/results/bench_sac_crawler.json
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


def _child(implementation: str, task: str, steps: int, warmup: int, seed: int) -> dict:
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
           "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    code = (f"import json, sys; sys.path.insert(0, {str(ROOT / 'tools')!r}); import bench_sac; "
            f"print(json.dumps(bench_sac.one_run({implementation!r}, {task!r}, {steps}, {warmup}, {seed})))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{implementation}: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else 'failed'}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    from npgpe.cli.common import Parser, UsageError

    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="crawler")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-json", type=Path, required=True)
    try:
        args = parser.parse_args(argv)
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
    except (UsageError, ValueError, RuntimeError) as error:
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
