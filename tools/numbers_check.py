"""Fingerprints of fixed-seed runs: every registered learner on every task, hashed bit for bit.

A refactoring that claims "numbers unchanged" runs this before and after: the digests of the
learning curves, the final parameters and the greedy scores of each (task, learner) run must
match exactly. Short runs (``--steps``) reach every code path a long run does: the draw, the
update, the baseline, generations of the episodic methods, the greedy evaluation.

    python tools/numbers_check.py --write docs/results/numbers_check.json   # record
    python tools/numbers_check.py --check docs/results/numbers_check.json   # compare, exit 1 on a change
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import npgpe
from npgpe.training import write_json

CURVE_KEYS = ("window_reward", "param_path", "scale_path")


def digest(result: dict) -> str:
    """sha256 over the curves, final parameters and scores of one run's result, as float64 bytes."""
    h = hashlib.sha256()
    for key in CURVE_KEYS:
        h.update(np.ascontiguousarray(result["curves"][key], dtype=float).tobytes())
    for key in ("final_mean_params", "final_average_reward_per_trial", "greedy_average_reward_per_trial"):
        h.update(np.asarray(result[key], dtype=float).tobytes())
    return h.hexdigest()


#: The tasks fingerprinted: the project's own continuing tasks (the gymnasium suite's runs are checked
#: against gymnasium itself, tests/tasks/test_gym.py).
TASKS = ("crawler", "crawler3", "lqr")


def fingerprints(steps: int, trials: int, seed: int) -> dict[str, str]:
    out = {}
    for task in TASKS:
        for learner in npgpe.learner_names(aliases=False):
            config = {"task": task, "learner": learner, "steps": steps, "trials": trials, "seed": seed,
                      "greedy_steps": 200}
            out[f"{task}/{learner}"] = digest(npgpe.train(config))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--trials", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--write", type=Path)
    action.add_argument("--check", type=Path)
    args = parser.parse_args(argv)
    found = fingerprints(args.steps, args.trials, args.seed)
    if args.write:
        write_json(args.write, {"steps": args.steps, "trials": args.trials, "seed": args.seed,
                                          "digests": found})
        print(f"{len(found)} fingerprints written to {args.write}")
        return 0
    stored = json.loads(args.check.read_text())
    if (stored["steps"], stored["trials"], stored["seed"]) != (args.steps, args.trials, args.seed):
        print(f"error: {args.check} was made with steps/trials/seed {stored['steps']}/{stored['trials']}/"
              f"{stored['seed']}", file=sys.stderr)
        return 2
    changed = sorted(k for k in set(stored["digests"]) | set(found) if stored["digests"].get(k) != found.get(k))
    for key in changed:
        print(f"changed: {key}")
    print(f"{len(found) - len(changed)} of {len(found)} runs bit-identical")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
