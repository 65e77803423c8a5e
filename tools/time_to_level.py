"""CPU seconds (and agent steps) each held-out run of a bench needed to reach a level of the normalised score.

For every finished cell of the bench directories: per run, the first window whose normalised window reward
(score − low) / (optimum − low), the report's normalisation (``scoring.reference_levels``), reaches
``--level``, at the window's last step, and that step × the run's CPU seconds per agent step (learner and
physics, as the report's "At equal compute" axis); null for a run that never reaches it.

    python tools/time_to_level.py docs/results/suite_bench --level 0.9 --out-json docs/results/suite_bench_time_to_0.9.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from npgpe.cli.common import Parser, UsageError, write_out_json
from npgpe.experiments import scoring


def time_to_level(window_reward: np.ndarray, steps: np.ndarray, cpu_per_step: float | None, low: float,
                  optimum: float, level: float) -> list[dict]:
    """Per run (a row of ``window_reward``): the step of the first window at or above ``level`` normalised,
    and its CPU seconds (None without a CPU measure); both None where no window reaches it."""
    normalised = (np.asarray(window_reward, dtype=float) - low) / (optimum - low)
    out = []
    for row in normalised:
        reached = np.flatnonzero(row >= level)
        step = int(steps[reached[0]]) if len(reached) else None
        out.append({"step": step, "cpu_seconds": None if step is None or cpu_per_step is None
                    else step * float(cpu_per_step)})
    return out


def read(benches: list[Path], level: float) -> dict[str, dict]:
    """task → method → budget → the runs' times, from the finished cells of ``benches`` read as one bench."""
    data = scoring.read_bench(benches)
    levels = {task: scoring.reference_levels(task) for task in {key[0] for key in data["cells"]}}  # once per task
    rows: dict[str, dict] = {}
    for (task, budget, method), cell in data["cells"].items():
        runs = time_to_level(cell["curve"], cell["steps"], cell["cpu_per_step"], *levels[task], level)
        seconds = [r["cpu_seconds"] for r in runs if r["cpu_seconds"] is not None]
        rows.setdefault(task, {}).setdefault(method, {})[str(budget)] = {
            "runs": runs, "reached": sum(r["step"] is not None for r in runs), "of": len(runs),
            "cpu_seconds_min": min(seconds) if seconds else None, "cpu_seconds_max": max(seconds) if seconds else None,
            "cpu_seconds_per_step": cell["cpu_per_step"]}
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="time_to_level.py", description=__doc__.splitlines()[0])
    parser.add_argument("bench", type=Path, nargs="+")
    parser.add_argument("--level", type=float, default=0.9)
    parser.add_argument("--out-json", type=Path)
    try:
        args = parser.parse_args(argv)
        if not np.isfinite(args.level):
            raise UsageError(f"--level must be a finite number, got {args.level}")
        try:
            rows = read(args.bench, args.level)
        except ValueError as error:
            raise UsageError(str(error)) from None
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for task, methods in rows.items():
        for method, budgets in methods.items():
            for budget, row in budgets.items():
                span = ("" if row["cpu_seconds_min"] is None
                        else f", {row['cpu_seconds_min']:.1f}–{row['cpu_seconds_max']:.1f} CPU s")
                print(f"{task} {method} {budget}: {row['reached']} of {row['of']} runs reach {args.level:g}{span}")
    if args.out_json:
        return write_out_json(args.out_json, {"level": args.level, "benches": [str(b) for b in args.bench],
                                              "cells": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
