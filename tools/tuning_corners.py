"""Every method's tuning corners on a task, checked before hours of tuning are spent there.

The corners are the farthest points the bench's tuning can reach (npgpe.experiments.tuning): each
axis two extension rounds beyond its 3 × 3 grid, held within its stated bounds. At each corner a short
run (2 trials) is checkpointed mid-way, extended through its checkpoint and compared with the longer
run done in one go: the same final parameters, or the corner is reported. A run that diverges (it
stops, and leaves no checkpoint to extend) is reported as such: the tuning scores it as its worst.
Exit 1 when a corner fails or its extension differs.

    python tools/tuning_corners.py --task hopper [--methods all] [--steps 1500]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)

from npgpe.experiments import sweep, tuning
from npgpe.experiments.bench import STUDY_VARIANTS, all_methods, parse_methods

ROUNDS_BEYOND = tuning.ROUNDS + 1  # the grid's ±1 and the extension rounds beyond it


def corners(method: str, task: str) -> list[dict]:
    """The four corners of ``method``'s two axes on ``task``, each clipped to its axis' bounds."""
    axes = tuning.axes(method, task)
    points = []
    for signs in itertools.product((-1, 1), repeat=len(axes)):
        point = {}
        for axis, sign in zip(axes, signs):
            value = axis.at(sign * ROUNDS_BEYOND)
            point[axis.key] = value if axis.contains(value) else axis.rounded(axis.low if sign < 0 else axis.high)
        points.append(point)
    return points


def check(method: str, task: str, point: dict, steps: int) -> str:
    """'ok', 'diverged: ...', or what went wrong at one corner."""
    config = sweep.make_config(task=task, learner=method, steps=steps, trials=2, seed=1000, hparams=point,
                               greedy_steps=200).to_json()
    config.update(checkpoint_every=steps // 3, window=max(steps // 15, 1))
    with tempfile.TemporaryDirectory() as tmp:
        try:
            first = npgpe.train(config, f"{tmp}/extended")
            if first.get("diverged") or first.get("invalid_physics"):
                return f"diverged: {first.get('stop_reason')}"
            extended = npgpe.train({**config, "steps": 2 * steps}, f"{tmp}/extended", resume=True)
            whole = npgpe.train({**config, "steps": 2 * steps}, f"{tmp}/whole")
        except Exception as error:  # noqa: BLE001 (what the tuning would meet, reported)
            return f"FAILED: {type(error).__name__}: {error}"
    return "ok" if extended["final_mean_params"] == whole["final_mean_params"] else "DIFFERS after the resume"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--methods", default="all", help="comma-separated, or all (and the study variants)")
    parser.add_argument("--steps", type=int, default=1500, help="steps of the first part (the whole run: twice)")
    args = parser.parse_args(argv)
    methods = ([*all_methods(), *(m for m in STUDY_VARIANTS if m != "npg-w-bounded")] if args.methods == "all"
               else parse_methods(args.methods))
    bad = 0
    for method in methods:
        for point in corners(method, args.task):
            outcome = check(method, args.task, point, args.steps)
            bad += outcome.startswith(("FAILED", "DIFFERS"))
            print(f"{args.task} {method} {point}: {outcome}", flush=True)
    print(f"{bad} corner(s) failed")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
