"""The leaderboard's episodic methods on the paper's 1-D LQR with their generic defaults, one command.

For each method (and NPG(w) for reference), ``--seeds`` runs of ``--trials`` trials × ``--steps``
agent steps through ``npgpe.training.train_all``, seeds ``--first-seed``, ... (held out from the tests'
seeds 0–4). Per seed the trial means are taken; the table gives mean ± standard error over the
seeds of: the final mean gain w, the final average reward of the learning policy (last 10 % of the
steps, exploration included), the greedy controller's mean reward (the runner's evaluation: no
exploration, 500 steps from rest) and the shortfall of the closed-form reward of the final w against that of
the Riccati gain, −(1 + w²)σ_δ²/(1 − (1 + w)²) (untruncated; the median over all trials). Writes
docs/results/lqr_methods.json and prints a Markdown table.

    python tools/lqr_methods.py [--seeds 10] [--trials 10] [--steps 20000]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.experiments import stats
from npgpe.training import default_hparams
from npgpe.algorithms import EPISODIC_LEARNERS as NAMES
from npgpe.training import RunConfig, train_all
from npgpe.training import write_json
from tasks import lqr

ROOT = Path(__file__).resolve().parents[1]
GREEDY_STEPS = 500  # the leaderboard's greedy evaluation (docs/LEADERBOARD.md)


def closed_form_average_reward(w: np.ndarray) -> np.ndarray:
    a = 1.0 + np.asarray(w)
    return np.where(np.abs(a) < 1, -(1 + np.asarray(w) ** 2) * lqr.NOISE_STD ** 2 / (1 - a * a), -np.inf)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--learners", "--agents", dest="agents", default=",".join(("npg-w", *NAMES)))
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/lqr_methods.json")
    args = parser.parse_args()
    optimum = float(closed_form_average_reward(lqr.riccati_gain()))
    rows = []
    print("| method | final w | final average reward (last 10 %) | greedy reward | median shortfall vs w* | "
          "trials within 5 % | seconds |\n|---|---|---|---|---|---|---|")
    for agent in args.agents.split(","):
        started = time.perf_counter()
        gains, final, greedy, shortfalls = [], [], [], []
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            result = train_all(RunConfig(task="lqr", learner=agent, steps=args.steps, trials=args.trials, seed=seed,
                                   workers=args.workers, greedy_steps=GREEDY_STEPS))
            w = result["final_mean_params"][:, 0]
            gains.append(w.mean())
            final.append(result["final_average_reward"].mean())
            greedy.append(result["greedy_average_reward"].mean())
            shortfalls.extend((closed_form_average_reward(w) / optimum - 1).tolist())
        shortfalls = np.array(shortfalls)
        row = {"agent": agent, "hparams": default_hparams(agent, "lqr"), "final_gain": stats.mean_se(gains),
               "final_average_reward": stats.mean_se(final), "greedy_average_reward": stats.mean_se(greedy),
               "median_shortfall": float(np.median(shortfalls)),
               "fraction_within_5_percent": float(np.mean(shortfalls <= 0.05)),
               "wall_seconds": time.perf_counter() - started}
        rows.append(row)
        fmt = lambda s: f"{s['mean']:.4f} ± {s['se']:.4f}"  # noqa: E731
        print(f"| {agent} | {fmt(row['final_gain'])} | {fmt(row['final_average_reward'])} | "
              f"{fmt(row['greedy_average_reward'])} | {100 * row['median_shortfall']:.1f} % | "
              f"{row['fraction_within_5_percent']:.2f} | {row['wall_seconds']:.0f} |", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, {"seeds": list(range(args.first_seed, args.first_seed + args.seeds)),
                                    "trials": args.trials, "steps": args.steps, "optimal_gain": lqr.riccati_gain(),
                                    "closed_form_optimum": optimum, "empirical_optimum": lqr.EMPIRICAL_OPTIMUM,
                                    "rows": rows})


if __name__ == "__main__":
    main()
