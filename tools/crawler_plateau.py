"""How much of the crawler's controller space moves the robot: random w ~ N(0, σ²I), held fixed.

For each σ in ``--sigmas``, ``--samples`` controllers w (6 parameters of the sigmoid perceptron)
are drawn from N(0, σ²I) and each is evaluated greedily (``npgpe.evaluate``: ``--steps`` agent
steps from rest, no exploration). Reported: the fraction whose mean reward exceeds 0.001 and
0.005 m/step, the largest, and the median |reward|. This is what an episodic method's first
candidates earn (docs/LEADERBOARD.md). Writes docs/results/crawler_plateau.json.

    python tools/crawler_plateau.py [--samples 200] [--steps 100] [--sigmas 0.5,1,4,10]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import npgpe
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--sigmas", default="0.5,1,4,10")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/crawler_plateau.json")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = []
    for sigma in (float(s) for s in args.sigmas.split(",")):
        rewards = npgpe.evaluate("crawler", sigma * rng.standard_normal((args.samples, 6)), args.steps, seed=args.seed)
        row = {"sigma": sigma, "above_0.001": float(np.mean(rewards > 0.001)), "above_0.005": float(np.mean(rewards > 0.005)),
               "max": float(rewards.max()), "median_abs": float(np.median(np.abs(rewards)))}
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, {"samples": args.samples, "steps": args.steps, "seed": args.seed, "rows": rows})


if __name__ == "__main__":
    main()
