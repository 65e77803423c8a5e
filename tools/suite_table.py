"""What every learner does on a suite task: finished run directories in one table.

For each run (one learner, its trials): the greedy return of each trial (10 evaluation episodes on
seeds training never used, result.json), the mean ± s.e. over the trials, the final training return
(the episodes that ended in the last 10 % of the steps), the wall time, the trial-steps per second and
the CPU milliseconds per agent step of one trial (learner and physics; "–" for runs that predate it);
rows of a task sorted by the mean greedy return. Writes the JSON and prints a markdown table per task.
``--keep TABLE``: the rows of an earlier table of this tool are kept for the (task, learner and the
hyper-parameters its run set) that none of the runs given covers (runs finished in an earlier session, whose directories are gone);
a kept row says so (``kept_from``).

    python tools/suite_table.py runs/suite-1m/swimmer-* --out-json docs/results/suite_1m_swimmer.json
        [--keep docs/results/suite_1m_swimmer.json]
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


def row(path: Path) -> dict:
    run = load_run(path)
    c, result = run.config, run.result
    return {"run": str(path), "task": c.task, "learner": c.learner, "trials": c.trials, "steps": c.steps,
            "seed": c.seed, "config": c.to_json(), "hparams": result["hparams"],
            "greedy_return_per_trial": result["greedy_average_reward_per_trial"],
            "greedy_return": mean_se(result["greedy_average_reward_per_trial"]),
            "final_training_return_per_trial": result["final_average_reward_per_trial"],
            "final_training_return": mean_se(result["final_average_reward_per_trial"]),
            "diverged": bool(result.get("diverged", False)), "stop_reason": result.get("stop_reason"), "wall_seconds": result["wall_seconds"],
            "trial_steps_per_second": result["trial_steps_per_second"],
            # the compute axis: CPU seconds per agent step of one trial, learner and physics (runs before
            # this was measured: None)
            "cpu_seconds_per_trial_step": result.get("cpu_seconds_per_trial_step"),
            "exploration_std": exploration_std(run.curves)}


def exploration_std(curves) -> dict | None:
    """The exploration std along the run (the learner's ``exploration_scale`` per window, curves.npz's
    scale_path (K, windows, ·)): the median over trials and coordinates in the first and the last window,
    and the largest in the last; None where the run has none."""
    scale = np.asarray(curves.get("scale_path", []), dtype=float) if curves is not None else np.empty(0)
    if scale.ndim != 3 or scale.shape[1] == 0:
        return None
    return {"first_window_median": float(np.median(scale[:, 0])), "last_window_median": float(np.median(scale[:, -1])),
            "last_window_largest": float(np.max(scale[:, -1]))}


def label(r: dict) -> str:
    """The learner, with the hyper-parameters its run set (``--set``), if any."""
    given = r.get("config", {}).get("hparams") or {}
    return r["learner"] + "".join(f" {key}={value}" for key, value in sorted(given.items()))


def _key(r: dict) -> tuple[str, str]:
    return r["task"], label(r)


def kept_rows(table: Path) -> list[dict]:
    """The rows of an earlier table, each marked with the table it came from."""
    try:
        rows = json.loads(table.read_text())["rows"]
        if not all(isinstance(r, dict) and {"task", "learner", "greedy_return"} <= r.keys() for r in rows):
            raise ValueError
    except OSError as error:
        raise ValueError(f"cannot read --keep {table}: {error.strerror or error}") from None
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"--keep {table} is not a table written by this tool") from None
    return [{**r, "kept_from": r.get("kept_from", str(table))} for r in rows]


def markdown(rows: list[dict], digits: int | None = None) -> str:
    """The tables; ``digits`` decimals for every return (default: 1 for the means, 0 per trial, the
    suite's scale; the crawler's m/step needs 4)."""
    mean_digits, trial_digits = (1, 0) if digits is None else (digits, digits)
    lines = []
    for task in sorted({r["task"] for r in rows}):
        mine = sorted((r for r in rows if r["task"] == task), key=lambda r: -np.nan_to_num(r["greedy_return"]["mean"],
                                                                                           nan=-np.inf))
        lines += [f"{task}:", "", "| learner | trials × steps | greedy return, mean ± s.e. | per trial | "
                  "final training return | exploration std: median first → last window (largest) | wall, trial-steps/s | "
                  "CPU ms per agent step |", "|---|---|---|---|---|---|---|---|"]
        for r in mine:
            g, f = r["greedy_return"], r["final_training_return"]
            if r["diverged"]:
                why = " ".join(str(r.get("stop_reason") or "not finite").split())
                lines.append(f"| {label(r)} | {r['trials']} × {r['steps']:,} | diverged ({why}) | | | | | |")
                continue
            m, t = mean_digits, trial_digits
            lines.append(f"| {label(r)} | {r['trials']} × {r['steps']:,} | {g['mean']:.{m}f} ± {g['se']:.{m}f} | "
                         + ", ".join(f"{x:.{t}f}" for x in r["greedy_return_per_trial"])
                         + f" | {f['mean']:.{m}f} ± {f['se']:.{m}f} | {_std(r)} | {r['wall_seconds']:.0f} s, "
                         f"{r['trial_steps_per_second']:,.0f} | {_cpu(r)} |")
        lines.append("")
    return "\n".join(lines)


def _std(r: dict) -> str:
    e = r.get("exploration_std")
    if not e:
        return "–"
    return f"{e['first_window_median']:.3g} → {e['last_window_median']:.3g} ({e['last_window_largest']:.3g})"


def _cpu(r: dict) -> str:
    value = r.get("cpu_seconds_per_trial_step")
    return "–" if value is None else f"{value * 1e3:.3g}"


def main(argv: list[str] | None = None) -> int:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--out-json", type=Path, required=True)
    parser.add_argument("--keep", type=Path, metavar="TABLE", help="an earlier table whose other rows are kept")
    parser.add_argument("--digits", type=int, default=None, help="decimals of every return in the markdown "
                        "(default: 1 for means, 0 per trial)")
    try:
        args = parser.parse_args(argv)
        if args.digits is not None and not 0 <= args.digits <= 12:
            raise ValueError(f"--digits must be between 0 and 12, got {args.digits}")
        finished = [p for p in args.runs if (p / "result.json").is_file()]
        kept = kept_rows(args.keep) if args.keep is not None else []
        if not finished and not kept:
            raise ValueError("none of the run directories given has finished (no result.json)")
        rows = [row(p) for p in finished]
        covered = {_key(r) for r in rows}
        rows += [r for r in kept if _key(r) not in covered]
        write_json(args.out_json, {"description": __doc__.splitlines()[0], "rows": rows,
                                   "unfinished": [str(p) for p in args.runs if p not in finished]})
    except (UsageError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"error: cannot write {args.out_json}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(markdown(rows, args.digits))
    return 0


if __name__ == "__main__":
    sys.exit(main())
