"""Why NPG(w) trails NPG(u) on the crawler: exploration growth, step size and horizon.

Runs NPG(w) with the tuned default, with a smaller α, with the exploration factor's step scaled
down (``exploration_step``) or frozen, NPG(w) with a diagonal Gaussian, and NPG(u) for reference,
all on the same seed, trials and budget; records the final average reward, the number of stuck
trials (final reward < 0.005 m per step), the greedy speed, the largest exploration std and the
largest |w| at the end, and the curve at quarter points.

    python tools/crawler_npgw_study.py [--trials 16] [--steps 40000] [--seed 3000] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.training import default_hparams
from npgpe.training import RunConfig, train_all
from npgpe.experiments.stats import standard_error
from npgpe.training import write_json
from tasks import crawler

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = [  # explicit values, so that the study does not move when the tuned defaults do
    ("npg-w", {"alpha": 1.0, "init_std": 1.0}),
    ("npg-w", {"alpha": 0.316, "init_std": 1.0}),
    ("npg-w", {"alpha": 1.0, "init_std": 1.0, "exploration_step": 0.1}),
    ("npg-w", {"alpha": 1.0, "init_std": 1.0, "exploration_step": 0.0}),
    ("npg-w-diag", {"alpha": 0.316, "init_std": 1.0}),
    ("npg-u", {"alpha": 0.1, "init_std": 0.2}),
]
STUCK = 0.005  # m per step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--steps", type=int, default=40000)
    parser.add_argument("--seed", type=int, default=3000, help="neither the tuning (1000, 2000) nor the Fig. 4 seed (0)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/npgw_study.json")
    args = parser.parse_args()
    rows = []
    for agent, overrides in VARIANTS:
        started = time.perf_counter()
        config = RunConfig(task="crawler", learner=agent, steps=args.steps, trials=args.trials, seed=args.seed,
                           hparams=overrides, workers=args.workers)
        result = train_all(config)
        final = result["final_average_reward"]
        curve = result["window_reward"].mean(axis=0)
        quarters = [int(q * config.n_windows) - 1 for q in (0.25, 0.5, 0.75, 1.0)]
        row = {
            "agent": agent, "overrides": overrides, "hparams": {**default_hparams(agent, "crawler"), **overrides},
            "final_average_reward_mean": float(final.mean()),
            "final_average_reward_se": float(standard_error(final)),
            "stuck_trials": int((final < STUCK).sum()),
            "greedy_speed_m_per_s": float(result["greedy_average_reward"].mean() / crawler.CONTROL_PERIOD),
            "largest_exploration_std": float(result["scale_path"][:, -1].max(axis=1).mean()),
            "largest_abs_weight": float(np.abs(result["final_mean_params"]).max(axis=1).mean()),
            "curve_at_quarters": {int(result["steps_axis"][i]): float(curve[i]) for i in quarters},
            "wall_seconds": time.perf_counter() - started,
        }
        rows.append(row)
        print(f"{agent:<10} {json.dumps(overrides):<28} final {row['final_average_reward_mean']:.4f} "
              f"± {row['final_average_reward_se']:.4f}  stuck {row['stuck_trials']}/{args.trials}  "
              f"greedy {row['greedy_speed_m_per_s']:.3f} m/s  max std {row['largest_exploration_std']:.3g}  "
              f"max |w| {row['largest_abs_weight']:.3g}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, {"trials": args.trials, "steps": args.steps, "seed": args.seed,
                                    "stuck_threshold": STUCK, "rows": rows})


if __name__ == "__main__":
    main()
