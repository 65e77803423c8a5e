"""Do greedy controllers start from rest when training restarts from rest?

The crawler is a continuing task: once the robot moves it never stands still again, so nothing in
the average-reward objective asks the mean controller to start from rest, and some learned limit
cycles coexist with a stable rest point (docs/FALLS.md). Here the README job's configuration
(``--learner``, the crawler defaults, ``--steps`` agent steps, ``--trials`` trials) is trained with
the crawler's ``time_limit`` set to T seconds: the robot is put back at rest every T / 0.2 agent
steps, the learner keeps θ and restarts its traces (the episodic protocol). T = inf is the
continuing task. Per (T, seed) and trial:

- final: the average reward over the last 10 % of the steps while exploring (m per agent step;
  with a finite T it includes the starts),
- greedy: the speed of the final mean controller from rest on the continuing task, 500 steps (the
  runs' greedy evaluation), m/s,

and per T, pooled over the seeds, how many trials' greedy controllers crawl (≥ 0.15 m/s, the
README's threshold) and how many trials stand still at the end even while exploring (final below
0.005 m/step, the standstill of docs/FALLS.md's falls).

    python tools/restart_study.py --seeds 1 2 3 --time-limits inf 100 40 20 --jobs 2 --out docs/results/restart_study.json

Resumable: each (T, seed) cell lands in --out when it finishes; a rerun with the same arguments
skips the cells there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import tasks
from npgpe.algorithms import learner_names
from npgpe.training import Plan, RunConfig, evaluate, train_all
from npgpe.training.rundir import write_json

CRAWLING = 0.15  # m/s: the README's "crawls" (issue: each greedy ≥ 0.15 m/s)
STANDING = 0.005  # m per agent step: a fall's standstill (tools/crawler_falls.py)
GREEDY_STEPS = 500  # the crawler's greedy evaluation


def _label(limit: float) -> str:
    return "inf" if math.isinf(limit) else f"{limit:g}"


def cell(learner: str, steps: int, trials: int, seed: int, limit: float, hparams: dict | None = None) -> dict:
    """One (T, seed): train, then the greedy speed from rest on the continuing task."""
    config = RunConfig(task="crawler", learner=learner, steps=steps, trials=trials, seed=seed, workers=1,
                       greedy_steps=0, task_kwargs={} if math.isinf(limit) else {"time_limit": limit},
                       hparams=dict(hparams or {}))
    result = train_all(config)
    period = tasks.get("crawler").control_period
    greedy = evaluate("crawler", result["final_mean_params"], GREEDY_STEPS, seed) / period
    return {"time_limit": _label(limit), "seed": seed, "final_m_per_step": result["final_average_reward"].tolist(),
            "greedy_m_per_s": np.asarray(greedy).tolist(), "diverged": bool(result["diverged"])}


def summary(cells: list[dict]) -> dict:
    out = {}
    for label in dict.fromkeys(c["time_limit"] for c in cells):
        mine = [c for c in cells if c["time_limit"] == label]
        final = np.concatenate([c["final_m_per_step"] for c in mine])
        greedy = np.concatenate([c["greedy_m_per_s"] for c in mine])
        out[label] = {"seeds": [c["seed"] for c in mine], "trials": int(len(greedy)),
                      "crawling_greedy": int(np.sum(greedy >= CRAWLING)), "standing_final": int(np.sum(final < STANDING)),
                      "final_mean": float(final.mean()), "final_se": float(final.std(ddof=1) / math.sqrt(len(final))),
                      "greedy_mean": float(greedy.mean()), "greedy_se": float(greedy.std(ddof=1) / math.sqrt(len(greedy)))}
    return out


def _time_limit(text: str) -> float:
    value = float(text)
    if math.isnan(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"a time limit must be a positive number of seconds or inf, got {text!r}")
    return value


def _setting(text: str) -> tuple[str, float]:
    key, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not sep or not key or not math.isfinite(number):
        raise ValueError(f"--set expects KEY=NUMBER, got {text!r}")
    return key, number


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learner", default="npg-u", choices=learner_names())
    parser.add_argument("--steps", type=int, default=30000)
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--seeds", type=int, nargs="+", required=True)
    parser.add_argument("--time-limits", type=_time_limit, nargs="+", default=[math.inf])
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--set", dest="hparams", action="append", default=[], metavar="KEY=VALUE",
                        help="a learner hyper-parameter, as npgpe train --set (repeatable)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if min(args.steps, args.trials, args.jobs) < 1 or min(args.seeds) < 0:
        print("restart_study: --steps, --trials and --jobs must be ≥ 1 and seeds ≥ 0", file=sys.stderr)
        return 2
    try:
        hparams = dict(_setting(text) for text in args.hparams)
        Plan.resolve(RunConfig(task="crawler", learner=args.learner, steps=args.steps, trials=args.trials,
                               seed=0, hparams=hparams))  # a bad key or value: one line, before any run
    except ValueError as error:
        print(f"restart_study: {error}", file=sys.stderr)
        return 2
    settings = {"learner": args.learner, "steps": args.steps, "trials": args.trials,
                **({"hparams": hparams} if hparams else {})}
    try:
        previous = json.loads(args.out.read_text()) if args.out.exists() else {"settings": settings, "cells": []}
        if previous.get("settings") != settings:
            raise ValueError(f"{args.out} holds another study ({previous.get('settings')}); choose another --out")
        cells = list(previous["cells"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        print(f"restart_study: {error}", file=sys.stderr)
        return 2
    done = {(c["time_limit"], c["seed"]) for c in cells}
    todo = [(limit, seed) for limit in args.time_limits for seed in args.seeds if (_label(limit), seed) not in done]
    command = "python tools/restart_study.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("forkserver")) as pool:
        futures = [pool.submit(cell, args.learner, args.steps, args.trials, seed, limit, hparams)
                   for limit, seed in todo]
        for future in futures:
            finished = future.result()
            cells.append(finished)
            cells.sort(key=lambda c: (-math.inf if c["time_limit"] == "inf" else -float(c["time_limit"]), c["seed"]))
            write_json(args.out, {"description": __doc__.split("\n\n")[1].replace("\n", " "), "command": command,
                                  "settings": settings, "crawling_m_per_s": CRAWLING, "standing_m_per_step": STANDING, "greedy_steps": GREEDY_STEPS,
                                  "summary": summary(cells), "cells": cells})
            print(f"T = {finished['time_limit']}, seed {finished['seed']}: greedy "
                  f"{np.round(finished['greedy_m_per_s'], 3).tolist()} m/s", flush=True)
    for label, row in summary(cells).items():
        print(f"T = {label}: {row['crawling_greedy']} of {row['trials']} greedy crawl, {row['standing_final']} stand "
              f"still while exploring; final "
              f"{row['final_mean']:.4f} ± {row['final_se']:.4f} m/step, greedy {row['greedy_mean']:.3f} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
