"""Does a run's greedy controller start from rest, and does it crawl once moving?

For each trial of a crawler run directory: the speed of its final mean controller u = ψ(s, w)
(no exploration) from rest, as the run's greedy evaluation measures it, and after ``--kick-steps``
steps of that controller plus Gaussian noise of std ``--kick-std`` (clipped to [0, 1]) have set the
robot moving; each over the last ``--count`` of ``--steps`` greedy steps, in m/s.

    python tools/greedy_start.py runs/demo [--kick-steps 100] [--kick-std 0.1] [--steps 600] [--count 400]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import tasks
from npgpe.training import controller_for, load_run, trial_generators


def speeds(task: str, params: np.ndarray, seed: int, kick_steps: int, kick_std: float, steps: int,
           count: int) -> np.ndarray:
    """m/s of each row of ``params`` over the last ``count`` of ``steps`` greedy steps after the kick."""
    controller = controller_for(task)
    streams = trial_generators(seed, list(range(len(params))), len(params))
    batch, noise = tasks.make_trials(task, streams["eval"], None), np.random.default_rng(seed)
    total = np.zeros(len(params))
    for t in range(kick_steps + steps):
        u = controller(controller.state_from_observation(batch.observe()), params)
        if t < kick_steps:
            u = np.clip(u + kick_std * noise.standard_normal(u.shape), 0.0, 1.0)
        r = batch.step(u)
        if t >= kick_steps + steps - count:
            total += r
    return total / count / tasks.get(task).control_period


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--kick-steps", type=int, default=100)
    parser.add_argument("--kick-std", type=float, default=0.1)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--count", type=int, default=400)
    args = parser.parse_args(argv)
    try:
        if not (args.kick_steps >= 0 and args.kick_std >= 0 and 1 <= args.count <= args.steps):
            raise ValueError("need --kick-steps ≥ 0, --kick-std ≥ 0 and 1 ≤ --count ≤ --steps")
        run = load_run(args.run)
        result = json.loads((args.run / "result.json").read_text())
        if run.config.task not in ("crawler", "crawler3"):
            raise ValueError(f"{args.run} is a {run.config.task} run; this tool measures the crawlers")
    except (ValueError, OSError) as error:
        print(f"greedy_start: error: {error}", file=sys.stderr)
        return 2
    params = np.asarray(result["final_mean_params"], dtype=float)
    rest = speeds(run.config.task, params, run.config.seed, 0, 0.0, args.steps, args.count)
    moving = speeds(run.config.task, params, run.config.seed, args.kick_steps, args.kick_std, args.steps, args.count)
    for k, (a, b) in enumerate(zip(rest, moving)):
        print(f"trial {k}: from rest {a:.3f} m/s, after {args.kick_steps} steps of noise {args.kick_std:g}: {b:.3f} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
