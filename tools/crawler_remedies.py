"""Remedies for NPG(w) on the crawler, each measured on the same seed, trials and horizon.

Rows (each labelled *paper* or *beyond the paper*): NPG(w) = Algorithm 1 with the crawler
defaults; the paper's variance-reduced baselines (``baseline=optimal``,
``optimal-per-parameter``); a slower exploration factor (``exploration_step``, PGPE practice);
the bounded exploration factor (``npg-w-bounded``, κ = 0.2 as the PGPE libraries, and tighter);
and NPG(u) with its defaults for reference. Every row runs through ``npgpe.train`` with the
same seed, so the environment streams are the same.

    python tools/crawler_remedies.py [--trials 16] [--steps 20000] [--seed 9400] [--workers 2] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import npgpe
import tasks
from npgpe.experiments.stats import mean_se
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]
STUCK = 0.005  # m/step: a trial below this final average reward does not crawl

ROWS = [
    ("Algorithm 1 (defaults)", "paper", "npg-w", {}),
    ("optimal baseline", "paper", "npg-w", {"baseline": "optimal"}),
    ("optimal per-parameter baseline", "paper", "npg-w", {"baseline": "optimal-per-parameter"}),
    ("exploration_step = 0.1", "beyond the paper", "npg-w", {"exploration_step": 0.1}),
    ("bounded C, κ = 0.2", "beyond the paper", "npg-w-bounded", {}),
    ("bounded C, κ = 0.01", "beyond the paper", "npg-w-bounded", {"max_relative_change": 0.01}),
    ("bounded C, κ = 0.002", "beyond the paper", "npg-w-bounded", {"max_relative_change": 0.002}),
    ("NPG(u) (defaults), reference", "paper", "npg-u", {}),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=9400)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rows", type=int, nargs="*", help="indices of the rows to run (default: all)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/crawler_remedies.json")
    args = parser.parse_args()
    period = tasks.get("crawler").control_period
    rows = []
    chosen = range(len(ROWS)) if not args.rows else args.rows
    print(f"{'remedy':<34}{'kind':<18}{'final (m/step)':>20}{'greedy (m/s)':>16}{'stuck':>7}{'max std':>9}")
    for index in chosen:
        label, kind, agent, overrides = ROWS[index]
        started = time.perf_counter()
        result = npgpe.train({"task": "crawler", "learner": agent, "steps": args.steps, "trials": args.trials,
                              "seed": args.seed, "hparams": overrides, "workers": args.workers})
        final = np.array(result["final_average_reward_per_trial"])
        greedy = np.array(result["greedy_average_reward_per_trial"]) / period
        scale = result["curves"]["scale_path"][:, -1].max(axis=1)
        row = {"remedy": label, "kind": kind, "agent": agent, "overrides": overrides, "hparams": result["hparams"],
               "final_average_reward": mean_se(final), "greedy_speed_m_per_s": mean_se(greedy),
               "stuck": int(np.sum(final < STUCK)), "largest_exploration_std_end": mean_se(scale),
               "final_per_trial": final.tolist(), "wall_seconds": time.perf_counter() - started}
        rows.append(row)
        f, g = row["final_average_reward"], row["greedy_speed_m_per_s"]
        print(f"{label:<34}{kind:<18}{f['mean']:>11.4f} ± {f['se']:.4f}{g['mean']:>9.3f} ± {g['se']:.3f}"
              f"{row['stuck']:>5}/{args.trials}{row['largest_exploration_std_end']['mean']:>9.3g}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, {"task": "crawler", "trials": args.trials, "steps": args.steps, "seed": args.seed,
                                    "stuck_threshold": STUCK, "rows": rows})


if __name__ == "__main__":
    main()
