"""Do the crawler defaults hold at a long horizon? Final average reward at 20 000 and 100 000 steps.

For each method (and each grid point, when ``--grid`` is given) one run of ``--long`` steps is
trained; the value "at ``--short`` steps" is read from the same run. That is exact, not an
approximation: a learner's trajectory does not depend on the number of steps it will be given,
so the mean reward over steps 0.9·short … short of the long run is bit for bit the final average
reward (last 10 %) of a run of ``short`` steps on the same seed, and the greedy speed at ``short``
steps is measured with the same, still unused, evaluation generators that run would use.

Reported per run (mean ± s.e. over the trials): final average reward at both horizons, their
paired difference long − short, how many trials lost reward, the greedy speed (mean controller,
no exploration, 500 steps from rest) at both horizons, and the largest exploration std and ‖w‖
(the trial medians) at both horizons.

    python tools/horizon_study.py [--methods npg-w npg-u nac-u] [--trials 16] [--seed 9200]
        [--short 20000] [--long 100000] [--grid npg-w:alpha=0.0316,0.1,0.316] [--set nac-u:forgetting=0.9]
        [--out docs/results/horizon_study.json]

Runs are appended to ``--out`` (one entry per method, hyper-parameters, seed, trials and horizon;
an entry already there is replaced), so the tuning sweep and the held-out evaluation live in one
file; ``--table`` prints the markdown tables of everything in it without training.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import tasks
from npgpe.cli.common import UsageError
from npgpe import training as runner
from npgpe.algorithms import learner_names
from npgpe.experiments.stats import mean_se
from npgpe.training import default_hparams, final_tail_start, learner_for
from npgpe.training.rundir import write_json

ROOT = Path(__file__).resolve().parents[1]
CONTROL_PERIOD_S = tasks.get("crawler").control_period  # the crawler's agent step, 0.2 s


def parse_assignments(items: list[str], multi: bool) -> dict[str, dict[str, list]]:
    """"METHOD:KEY=V[,V...]" → {method: {key: [values]}}; one value each unless ``multi``."""
    out: dict[str, dict[str, list]] = {}
    for item in items:
        method, sep, rest = item.partition(":")
        key, eq, values = rest.partition("=")
        if not sep or not eq or not key or not values:
            raise UsageError(f"{item!r} must look like METHOD:KEY=VALUE{'[,VALUE...]' if multi else ''}")
        parsed = []
        for v in values.split(","):
            try:
                parsed.append(float(v))
            except ValueError:
                parsed.append(v)
        if not multi and len(parsed) != 1:
            raise UsageError(f"{item!r}: one value per --set (use --grid for several)")
        out.setdefault(method, {})[key] = parsed
    return out


def horizon_run(method: str, overrides: dict, trials: int, seed: int, short: int, long: int,
                greedy_steps: int) -> dict:
    window = short // 10  # the curve's points: the short horizon's last 10 % is exactly its last window
    config = runner.RunConfig(task="crawler", learner=method, steps=long, trials=trials, seed=seed,
                              hparams=dict(overrides), workers=1, window=window, greedy_steps=greedy_steps)
    result = runner.train_all(config)
    short_window = final_tail_start(short) // window  # steps 0.9·short … short: a short run's final 10 %
    at_short = result["window_reward"][:, short_window]
    at_long = result["final_average_reward"]
    greedy_short = runner.evaluate("crawler", result["param_path"][:, short_window], config.greedy_steps, seed=seed)
    curve = result["window_reward"].mean(axis=0)
    max_std = result["scale_path"].max(axis=2)
    w_norm = np.linalg.norm(result["param_path"], axis=2)
    return {
        "method": method, "overrides": overrides, "hparams": {k: v for k, v in result["hparams"].items()},
        "seed": seed, "trials": trials, "short": short, "long": long, "diverged": bool(result["diverged"]),
        "at_short": mean_se(at_short), "at_long": mean_se(at_long), "long_minus_short": mean_se(at_long - at_short),
        "trials_losing": int(np.sum(at_long < at_short)),
        "greedy_speed_short_m_per_s": mean_se(greedy_short / CONTROL_PERIOD_S),
        "greedy_speed_long_m_per_s": mean_se(result["greedy_average_reward"] / CONTROL_PERIOD_S),
        "peak_of_trial_mean_curve": {"step": int((np.nanargmax(curve) + 1) * window), "reward": float(np.nanmax(curve))},
        "median_max_std": {"short": float(np.median(max_std[:, short_window])), "long": float(np.median(max_std[:, -1]))},
        "median_w_norm": {"short": float(np.median(w_norm[:, short_window])), "long": float(np.median(w_norm[:, -1]))},
        "trial_mean_curve": {"window": window, "reward": [float(v) for v in curve]},
        "per_trial": {"at_short": at_short.tolist(), "at_long": at_long.tolist()},
        "wall_seconds": float(result["wall_seconds"]),
    }


def _pm(stat: dict, digits: int = 4) -> str:
    return f"{stat['mean']:.{digits}f} ± {stat['se']:.{digits}f}"


def table(entries: list[dict]) -> str:
    head = ("| method | seed | trials | hyper-parameters (non-default) | short / long | at short | at long "
            "| long − short | trials losing | greedy m/s short / long | peak of the mean curve "
            "| max std short / long | ‖w‖ short / long |\n|" + "---|" * 13)
    rows = []
    for e in entries:
        changed = ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}"
                            for k, v in e["overrides"].items()) or "defaults"
        rows.append(
            f"| {e['method']} | {e['seed']} | {e['trials']} | {changed} | {e['short'] // 1000} k / {e['long'] // 1000} k "
            f"| {_pm(e['at_short'])} | {_pm(e['at_long'])} "
            f"| {_pm(e['long_minus_short'])} | {e['trials_losing']}/{e['trials']} "
            f"| {e['greedy_speed_short_m_per_s']['mean']:.3f} / {e['greedy_speed_long_m_per_s']['mean']:.3f} "
            f"| {e['peak_of_trial_mean_curve']['reward']:.4f} at {e['peak_of_trial_mean_curve']['step']} "
            f"| {e['median_max_std']['short']:.3g} / {e['median_max_std']['long']:.3g} "
            f"| {e['median_w_norm']['short']:.3g} / {e['median_w_norm']['long']:.3g} |")
    return head + "\n" + "\n".join(rows)


def main(argv=None) -> int:
    try:
        return _main(argv)
    except UsageError as error:
        print(f"horizon_study: error: {error}", file=sys.stderr)
        return 2


def _main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["npg-w", "npg-u", "nac-u"], choices=learner_names())
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--seed", type=int, default=9200, help="reporting seed (the tuning grid used 9000)")
    parser.add_argument("--short", type=int, default=20000)
    parser.add_argument("--long", type=int, default=100000)
    parser.add_argument("--grid", action="append", default=[], help="METHOD:KEY=V1,V2,... one run per value")
    parser.add_argument("--set", action="append", default=[], help="METHOD:KEY=VALUE for every run of METHOD")
    parser.add_argument("--greedy-steps", type=int, default=500)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/horizon_study.json")
    parser.add_argument("--table", action="store_true", help="print the tables of --out and exit")
    args = parser.parse_args(argv)
    if args.short <= 0 or args.short % 10 or args.long % (args.short // 10) or args.long < args.short:
        raise UsageError("--short must be a positive multiple of 10 and --long ≥ --short a multiple of --short / 10")
    if args.trials < 2:
        raise UsageError("--trials must be at least 2 (a standard error needs two)")
    try:
        report = json.loads(args.out.read_text()) if args.out.exists() else {"runs": []}
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UsageError(f"{args.out} is not a results file of this tool ({error})") from None
    if args.table:
        print(table(report["runs"]))
        return 0
    grids = parse_assignments(args.grid, multi=True)
    fixed = {m: {k: v[0] for k, v in kv.items()} for m, kv in parse_assignments(args.set, multi=False).items()}
    for method in set(grids) | set(fixed):
        if method not in args.methods:
            raise UsageError(f"--grid/--set names {method!r}, which is not among --methods")
        unknown = (set(grids.get(method, {})) | set(fixed.get(method, {}))) - set(default_hparams(method, "crawler"))
        if unknown:
            raise UsageError(f"{method} has no hyper-parameter {sorted(unknown)[0]!r}")

    plans = {}
    for method in args.methods:
        points = [dict(fixed.get(method, {}))]
        for key, values in grids.get(method, {}).items():
            points = [dict(p, **{key: v}) for p in points for v in values]
        for overrides in points:  # every point's values are checked before any training starts
            try:
                learner_for("crawler", method, [np.random.default_rng(0)], **overrides)
            except ValueError as error:
                raise UsageError(str(error)) from None
        plans[method] = points

    report.update({
        "description": "final average reward (m per 0.2 s step, mean over the last 10 % of steps) of the crawler "
                       "defaults at two horizons, both read from one long run per setting",
        "machine": platform.processor() or platform.machine(),
    })
    for method in args.methods:
        for overrides in plans[method]:
            started = time.perf_counter()
            entry = horizon_run(method, overrides, args.trials, args.seed, args.short, args.long, args.greedy_steps)
            key = (method, json.dumps(overrides, sort_keys=True), args.seed, args.trials, args.short, args.long)
            report["runs"] = [e for e in report["runs"]
                              if (e["method"], json.dumps(e["overrides"], sort_keys=True), e["seed"], e["trials"],
                                  e["short"], e["long"]) != key] + [entry]
            args.out.parent.mkdir(parents=True, exist_ok=True)
            write_json(args.out, report)
            print(table([entry]).splitlines()[-1], f"({time.perf_counter() - started:.0f} s)", flush=True)
    print(table(report["runs"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
