"""A reproduction table's numbers from finished run directories: every trial's greedy return (10
evaluation episodes on unused seeds, result.json), its mean training return over the last 10 % of
the steps, its best learning-curve window, and over all trials of all runs the mean, standard error
(std / √N, N trials), std and median of the greedy return.

    python tools/ars_summary.py runs/ars-swimmer runs/ars-swimmer-5 --description "..." \
        --out-json docs/results/ars_swimmer.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.cli.common import Parser, UsageError
from npgpe.experiments.stats import mean_se
from npgpe.training import load_run, write_json


def run_row(path: Path) -> dict:
    run = load_run(path)
    c = run.config
    flags = " ".join(f"--set {k}={json.dumps(v) if isinstance(v, bool) else v}" for k, v in
                     {**c.task_kwargs, **c.hparams}.items())
    return {"command": f"npgpe train --task {c.task} --learner {c.learner} --steps {c.steps} --trials {c.trials} "
                       f"--seed {c.seed} {flags} --workers {c.workers} --window {c.window} --out {path}",
            "config": c.to_json(), "versions": run.result.get("versions"), "hparams": run.result["hparams"],
            "greedy_return_per_trial": run.result["greedy_average_reward_per_trial"],
            "final_training_return_per_trial": run.result["final_average_reward_per_trial"],
            "best_window_return_per_trial": np.nanmax(run.curves["window_reward"], axis=1).tolist(),
            "wall_seconds": run.result["wall_seconds"], "trial_steps_per_second": run.result["trial_steps_per_second"],
            "window_steps": run.curves["steps"].tolist(), "window_return": run.curves["window_reward"].tolist()}


def summary(paths: list[Path], description: str, threshold: float) -> dict:
    runs = [run_row(p) for p in paths]
    greedy = np.array([g for r in runs for g in r["greedy_return_per_trial"]], dtype=float)
    stats = mean_se(greedy)
    return {"description": description, "greedy_return_mean": stats["mean"], "greedy_return_se": stats["se"],
            "greedy_return_std": float(np.std(greedy, ddof=1)), "greedy_return_median": float(np.median(greedy)),
            f"seeds_above_{threshold:g}": int(np.sum(greedy > threshold)), "runs": runs}


def main(argv: list[str] | None = None) -> int:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--description", required=True)
    parser.add_argument("--threshold", type=float, default=150.0, help="count the trials above this greedy return")
    parser.add_argument("--out-json", type=Path, required=True)
    try:
        args = parser.parse_args(argv)
        table = summary(args.runs, args.description, args.threshold)
        write_json(args.out_json, table)
    except (UsageError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"error: cannot write {args.out_json}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(f"{args.out_json}: greedy {table['greedy_return_mean']:.1f} ± {table['greedy_return_se']:.1f} "
          f"(mean ± s.e., {sum(len(r['greedy_return_per_trial']) for r in table['runs'])} trials; "
          f"median {table['greedy_return_median']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
