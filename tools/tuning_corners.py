"""Every method's farthest tuning points on a task, checked before hours of tuning are spent there.

The tuning (npgpe.experiments.tuning) starts from a 3 × 3 grid, lattice steps k = −1, 0, 1 on each of
two axes, and each of its ROUNDS extension rounds adds the missing lattice neighbours of the best point,
one axis at a time. So the farthest it can go along one axis is k = ±(1 + ROUNDS), with the other axis
on its grid's edge (k = ±1): the eight points checked here, each value held to the last lattice point
within its axis' stated bounds. At each a short run (2 trials) is checkpointed mid-way, extended through
its checkpoint and compared with the longer run done in one go: the same final parameters, or the point
is reported. A run that diverges (it stops, and leaves no checkpoint to extend) is reported as such:
the tuning scores it as its worst. Exit 1 when a point fails or its extension differs.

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

FARTHEST = 1 + tuning.ROUNDS  # the grid's edge, then one lattice step per extension round


def _within(axis, k: int):
    """The lattice value at k, or the last one toward the centre that lies within the axis' bounds."""
    step = -1 if k > 0 else 1
    while not axis.contains(axis.at(k)):
        k += step
    return axis.at(k)


def corners(method: str, task: str) -> list[dict]:
    """The eight farthest points the tuning of ``method`` on ``task`` can reach: one axis at k = ±FARTHEST,
    the other at ±1."""
    axes = tuning.axes(method, task)
    points = []
    for far, near in (axes, axes[::-1]):
        for k_far, k_near in itertools.product((-FARTHEST, FARTHEST), (-1, 1)):
            values = {far.key: _within(far, k_far), near.key: _within(near, k_near)}
            points.append({axis.key: values[axis.key] for axis in axes})  # in the axes' order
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
    # all: every method and the variants the suite's tuning runs (npg-w-bounded is the crawler's study of C's
    # growth, docs/RESULTS.md, and no suite tuning names it; --methods npg-w-bounded checks it all the same)
    methods = ([*all_methods(), *(m for m in STUDY_VARIANTS if m != "npg-w-bounded")] if args.methods == "all"
               else parse_methods(args.methods))
    bad = 0
    for method in methods:
        for point in corners(method, args.task):
            outcome = check(method, args.task, point, args.steps)
            bad += outcome.startswith(("FAILED", "DIFFERS"))
            print(f"{args.task} {method} {point}: {outcome}", flush=True)
    print(f"{bad} point(s) failed")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
