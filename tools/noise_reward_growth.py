"""Exploration growth under rewards that are pure noise: the learner alone, no physics.

Each step the learner acts on s = [o, 1] with o = its previous action clipped to [0, 1] (a servo
that reaches its command; the crawler's observation is the arm's joint angles normalised to
[0, 1]), and receives r_t ~ N(0, 0.02²) drawn independently of the action, the scale of the
crawler's per-step progress. The true gradient of E[r] is then 0 for every θ, so any drift of w
or of the exploration std is the estimator's noise. Controller: the crawler's sigmoid
perceptron (n = 6); hyper-parameters: ``default_hparams(name, "crawler")`` with the overrides
listed per row. Reported per row, over the trials: the growth factor of the largest
exploration std (largest std at the end / at the start; the max over trials and the mean over
trials, the max of 16 being noisy) and the largest |w| at the end (max and mean over trials).

    python tools/noise_reward_growth.py [--trials 16] [--steps 20000] [--seed 0] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.controllers import SigmoidPerceptron
from npgpe.algorithms import make_learner
from npgpe.training import Policy
import tasks
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]
REWARD_STD = 0.02  # m per step, the crawler's progress scale (issue: r ~ N(0, 0.02²))
VARIANTS = (
    [("npg-w", {"baseline": kind, "exploration_step": step})
     for kind in ("average", "optimal", "optimal-per-parameter") for step in (1.0, 0.3, 0.1)]
    + [("npg-w-diag", {}), ("npg-u", {})]
)


def measure(agent: str, overrides: dict, trials: int, steps: int, seed: int) -> dict:
    """Run one variant; every draw from per-trial Generators of SeedSequence(seed)."""
    controller = SigmoidPerceptron()
    children = np.random.SeedSequence(seed).spawn(trials)
    learner_rngs = [np.random.default_rng(child.spawn(2)[0]) for child in children]
    reward_rngs = [np.random.default_rng(child.spawn(2)[1]) for child in children]
    learner = make_learner(agent, controller, learner_rngs, task_defaults=tasks.get("crawler").learner_defaults, **overrides)
    initial_std = learner.exploration_scale().max(axis=1)
    o = np.full((trials, controller.n_controls), 0.5)
    policy = Policy(learner, controller)
    for _ in range(steps):
        u = policy.act(controller.state_from_observation(o))
        policy.learn(np.array([REWARD_STD * rng.standard_normal() for rng in reward_rngs]))
        o = np.clip(u, 0.0, 1.0)
    growth = learner.exploration_scale().max(axis=1) / initial_std
    largest_weight = np.abs(learner.mean_params).max(axis=1)
    return {
        "agent": agent, "overrides": overrides, "hparams": learner.hparams,
        "std_growth_max_over_trials": float(growth.max()), "std_growth_mean_over_trials": float(growth.mean()),
        "abs_w_max_over_trials": float(largest_weight.max()), "abs_w_mean_over_trials": float(largest_weight.mean()),
        "std_growth_per_trial": growth.tolist(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/noise_reward_growth.json")
    args = parser.parse_args()
    rows, started = [], time.perf_counter()
    print(f"{'agent':<11}{'baseline':<23}{'expl. step':>10}{'std growth max':>16}{'mean':>8}"
          f"{'|w| max':>10}{'mean':>8}")
    for agent, overrides in VARIANTS:
        row = measure(agent, overrides, args.trials, args.steps, args.seed)
        rows.append(row)
        print(f"{agent:<11}{row['hparams']['baseline']:<23}{row['hparams']['exploration_step']:>10g}"
              f"{row['std_growth_max_over_trials']:>16.3g}{row['std_growth_mean_over_trials']:>8.3g}"
              f"{row['abs_w_max_over_trials']:>10.3g}{row['abs_w_mean_over_trials']:>8.3g}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, {"trials": args.trials, "steps": args.steps, "seed": args.seed,
                                    "reward_std": REWARD_STD, "wall_seconds": time.perf_counter() - started,
                                    "rows": rows})


if __name__ == "__main__":
    main()
