"""Falls of crawler learners: for each trial that loses its gait, how large the updates were when it did.

A fall: a trial whose window reward drops below 0.005 m/step after having exceeded 0.02 m/step.
The run is the library's (``npgpe.training.train_chunk`` on a plan whose chunks are the trials
asked for, with their own generators, so a trial is the same trajectory as in the full run); a
``Callback`` measures, per trial and window of ``--window`` steps:

- kl_step_max / kl_step_sum: the largest and the summed KL divergence of one step's update,
  KL(π_θt ‖ π_θt+1), exact: at the state s_t of that step for the control-based learners
  (π_U(u|s, θ) = N(ψ(s, w), DᵀD)), of the search distribution μ(w̃|θ) = N(w, CᵀC) for NPG(w);
- kl_window: the KL between the policies at the window's start and end, averaged over the window's
  states (control-based) or of μ (NPG(w)): what one window changed, step sizes and drift together;
- dw_sum / dw_max: Σ‖Δw‖ and the largest single-step ‖Δw‖ (the controller-parameter part of θ);
- std_min / std_max: the exploration stds at the window's start (of u for the control-based learners,
  of w̃ for NPG(w));

and, per trial, the greedy reward of its final mean controller (the run's greedy evaluation from rest).

    python tools/crawler_falls.py --learner npg-u --trials 4 --steps 30000 --seed 0 [--window 300]
        [--set KEY=VALUE] [--only 1 4] [--part-size 10] [--jobs 2] --out runs/falls/NAME
    python tools/crawler_falls.py --compare BEFORE AFTER     # the paired table of two measurements

Resumable: the trials run in parts of ``--part-size``; each part's numbers land in
``OUT/part-<first trial>.npz`` when it finishes, and a rerun with the same arguments skips the parts
already there (``--summary-only`` summarises the parts there and runs nothing). ``OUT/summary.json`` holds every fall with the sizes above for its windows, and the
same sizes over the windows of the trials that never fell which follow a window with a gait (their
50th, 99th and 100th percentiles): how large an update made while crawling usually is.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from multiprocessing import get_context
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.algorithms import learner_names
from npgpe.cli.common import setting
from npgpe.algorithms.base import from_upper_entries
from npgpe.algorithms.registry import identity_hparams
from npgpe.algorithms.distributions import gaussian_kl, unflatten_cholesky
from npgpe.training import Callback, Plan, RunConfig, train_chunk
from npgpe.training.rundir import write_json

GAIT, STOPPED = 0.02, 0.005  # m per agent step: "a gait" and "stood still" (the fall definition)
MEASURES = ("kl_step_max", "kl_step_sum", "kl_window", "dw_sum", "dw_max", "std_min", "std_max")


class UpdateSizes(Callback):
    """The per-window sizes of the module docstring, collected inside the library's loop."""

    def __init__(self, trials: int, n_windows: int, window: int):
        self.sizes = {name: np.zeros((trials, n_windows)) for name in MEASURES}
        self.window = window

    def on_start(self, chunk, start: int) -> None:
        self.parameter_based = not hasattr(chunk.learner, "act")
        self.theta = chunk.learner.theta.copy()
        self._open_window(chunk)

    def _policy(self, chunk, theta, s=None):
        """(mean, upper-triangular factor) of π_θ at states s (control-based), or of μ(w̃|θ)."""
        n = chunk.plan.controller.n_params
        if self.parameter_based:
            return unflatten_cholesky(theta, n)
        factor = from_upper_entries(theta[:, n:], chunk.plan.controller.n_controls)
        return chunk.plan.controller(s, theta[:, :n]), factor

    def _open_window(self, chunk) -> None:
        self.window_start, self.states = chunk.learner.theta.copy(), []

    def on_step(self, chunk, t, s, u, r) -> None:
        theta, k = chunk.learner.theta, t // self.window
        if not self.parameter_based:
            self.states.append(s.copy())
        kl = gaussian_kl(*self._policy(chunk, self.theta, s), *self._policy(chunk, theta, s))
        dw = np.sqrt(np.sum((theta - self.theta)[:, :chunk.plan.controller.n_params] ** 2, axis=1))
        sizes = self.sizes
        np.maximum(sizes["kl_step_max"][:, k], kl, out=sizes["kl_step_max"][:, k])
        sizes["kl_step_sum"][:, k] += kl
        np.maximum(sizes["dw_max"][:, k], dw, out=sizes["dw_max"][:, k])
        sizes["dw_sum"][:, k] += dw
        self.theta = theta.copy()

    def on_window(self, chunk, index: int) -> None:
        start, end = self.window_start, chunk.learner.theta
        if self.parameter_based:
            kl = gaussian_kl(*self._policy(chunk, start), *self._policy(chunk, end))
        else:
            kl = np.mean([gaussian_kl(*self._policy(chunk, start, s), *self._policy(chunk, end, s))
                          for s in self.states], axis=0)
        self.sizes["kl_window"][:, index] = kl
        scale = chunk.learner.exploration_scale(start)
        self.sizes["std_min"][:, index], self.sizes["std_max"][:, index] = scale.min(axis=1), scale.max(axis=1)
        self._open_window(chunk)


def _identity(measured: dict) -> dict:
    """A config.json's content without the neutral options at their defaults (``identity_hparams``), so
    that a measurement made before such an option existed resumes."""
    learner = measured["run"]["learner"]
    run = {**measured["run"], "hparams": identity_hparams(learner, measured["run"]["hparams"])}
    return {**measured, "run": run, "hparams": identity_hparams(learner, measured["hparams"])}


def run_part(config: RunConfig, trials: tuple[int, ...]) -> dict[str, np.ndarray]:
    """The window rewards and update sizes of ``trials`` of the run ``config``."""
    plan = replace(Plan.resolve(config), chunks=(tuple(trials),))
    sizes = UpdateSizes(len(trials), config.n_windows, config.window)
    result = train_chunk(plan, callbacks=[sizes])
    if result["stopped"]:
        raise RuntimeError(f"trials {trials} stopped early: {result['stopped']}")
    return {"trials": np.array(trials), "window_reward": np.asarray(result["window_reward"], dtype=float),
            "greedy_reward": np.asarray(result["greedy_average_reward"], dtype=float), **sizes.sizes}


def _run_and_save(config: RunConfig, trials: tuple[int, ...], path: Path) -> str:
    started = time.perf_counter()
    arrays = run_part(config, trials)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return f"trials {trials[0]}–{trials[-1]}: {time.perf_counter() - started:.0f} s"


def falls(window_reward: np.ndarray) -> list[dict]:
    """Every fall of the trials' window rewards (K, W): the first window below STOPPED after one above GAIT."""
    found = []
    for k, reward in enumerate(window_reward):
        above = np.flatnonzero(reward > GAIT)
        if above.size == 0:
            continue
        below = np.flatnonzero((reward < STOPPED) & (np.arange(reward.size) > above[0]))
        if below.size:
            w = int(below[0])
            found.append({"row": k, "window": w, "recovered": bool(np.any(reward[w:] > GAIT))})
    return found


def summarise(parts: list[dict[str, np.ndarray]], config: RunConfig, lead: int = 3) -> dict:
    """The falls with their windows' sizes, against every window of the trials that never fell."""
    data = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    found = falls(data["window_reward"])
    tail = max(1, data["window_reward"].shape[1] // 10)
    final = data["window_reward"][:, -tail:].mean(axis=1)  # the run's final average reward when windows tile it
    fallen = {f["row"] for f in found}
    steady = np.array([k for k in range(data["trials"].size) if k not in fallen], dtype=int)
    # the windows of the trials that never fell, each following a window with a gait: updates made while crawling
    crawling = data["window_reward"][steady, :-1] > GAIT
    population = {name: {q: float(np.percentile(data[name][steady, 1:][crawling], q)) if crawling.any() else None
                         for q in (50, 99, 100)} for name in MEASURES}
    events = []
    for f in found:
        k, w = f["row"], f["window"]
        windows = list(range(max(0, w - lead), w + 1))
        events.append({"trial": int(data["trials"][k]), "fall_window_end_step": (w + 1) * config.window,
                       "peak_before": float(data["window_reward"][k, :w].max()),
                       "reward_after": float(data["window_reward"][k, w:].mean()), "recovered": f["recovered"],
                       "windows_end_step": [(i + 1) * config.window for i in windows],
                       "window_reward": data["window_reward"][k, windows].tolist(),
                       **{name: data[name][k, windows].tolist() for name in MEASURES}})
    return {"task": config.task, "learner": config.learner, "hparams": config.hparams, "trials": config.trials,
            "steps": config.steps, "seed": config.seed, "window": config.window,
            "fall_definition": f"window reward < {STOPPED} after a window > {GAIT} (m per agent step)",
            "trials_measured": data["trials"].tolist(), "falls": events, "trials_fallen": len(fallen),
            "trials_steady": int(steady.size),
            "crawling_windows_percentiles": population,
            "final_average_reward": {"mean": float(final.mean()), "per_trial": final.tolist(),
                                     "definition": f"mean reward of the last {tail} windows (10 % of the run)"},
            "greedy_reward": None if "greedy_reward" not in data else {  # parts measured before greedy was
                "mean": float(np.mean(data["greedy_reward"])), "per_trial": data["greedy_reward"].tolist(),
                "trials_below_gait": int(np.sum(data["greedy_reward"] < GAIT))}}


def _chunks(trials: list[int], part_size: int) -> list[tuple[int, ...]]:
    return [tuple(trials[a:a + part_size]) for a in range(0, len(trials), part_size)]


def _part_path(out: Path, chunk: tuple[int, ...]) -> Path:
    return out / f"part-{chunk[0]:04d}.npz"


def _parts(out: Path, chunks) -> list[dict[str, np.ndarray]]:
    """The parts of ``chunks`` already measured in ``out``."""
    return [dict(np.load(_part_path(out, c))) for c in chunks if _part_path(out, c).exists()]


def _write_summary(out: Path, chunks, config: RunConfig, hparams: dict) -> dict:
    parts = _parts(out, chunks)
    report = {**summarise(parts, config), "resolved_hparams": hparams, "complete": len(parts) == len(chunks)}
    write_json(out / "summary.json", report)
    return report


def compare(before: Path, after: Path) -> str:
    """A markdown table of two measurements of the same trials (e.g. a remedy off and on), paired per trial."""
    rows, data = [], []
    for out in (before, after):
        stored = json.loads((out / "config.json").read_text())
        config = RunConfig(**stored["run"])
        parts = _parts(out, _chunks(stored["trials"], stored["part_size"]))
        data.append((out.name, stored["hparams"], summarise(parts, config)))
    n = min(len(d[2]["trials_measured"]) for d in data)
    finals = [np.array(d[2]["final_average_reward"]["per_trial"][:n]) for d in data]
    greedy = [np.array(d[2]["greedy_reward"]["per_trial"][:n]) for d in data]
    lines = [f"Trials 0–{n - 1} of both (paired):", "",
             "| measurement | falls (trial at step, window KL) | final average reward | greedy reward | greedy below 0.02 "
             "| window KL of crawling windows: median / 99th pct / max |", "|---|---|---|---|---|---|"]
    for (name, _, report), final, green in zip(data, finals, greedy):
        falls_here = [f"{e['trial']} at {e['fall_window_end_step']}, {max(e['kl_window']):.3g}"
                      for e in report["falls"] if e["trial"] < n]
        kl = report["crawling_windows_percentiles"]["kl_window"]
        kl = "—" if kl[50] is None else f"{kl[50]:.3g} / {kl[99]:.3g} / {kl[100]:.3g}"
        lines.append(f"| {name} | {len(falls_here)}: {'; '.join(falls_here) or '—'} | {mean_se(final)} | {mean_se(green)} "
                     f"| {int(np.sum(green < GAIT))} | {kl} |")
    diff_final, diff_greedy = finals[1] - finals[0], greedy[1] - greedy[0]
    lines += ["", f"Paired, second minus first: final {mean_se(diff_final)} (higher in {int(np.sum(diff_final > 0))} of {n} "
              f"trials), greedy {mean_se(diff_greedy)} (m per agent step)."]
    return "\n".join(lines)


def mean_se(x: np.ndarray) -> str:
    return f"{np.mean(x):.4f} ± {np.std(x, ddof=1) / np.sqrt(len(x)):.4f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learner", choices=learner_names(), help="required unless --summary-only")
    parser.add_argument("--set", action="append", default=[], help="KEY=VALUE, a learner hyper-parameter")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=30000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--window", type=int, default=0, help="steps per window (0: steps // 100, the run's)")
    parser.add_argument("--only", type=int, nargs="+", help="these trials of the run, not all of them")
    parser.add_argument("--greedy-steps", type=int, default=-1, help="steps of the greedy evaluation (-1: the task's)")
    parser.add_argument("--part-size", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", type=Path, help="the measurement's directory (required unless --compare)")
    parser.add_argument("--summary-only", action="store_true", help="summarise the parts already in --out, run nothing")
    parser.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"),
                        help="print the paired table of two measurements of the same trials, run nothing")
    args = parser.parse_args(argv)
    if args.compare:
        try:
            print(compare(*args.compare))
        except (ValueError, OSError, KeyError, TypeError) as error:
            print(f"crawler_falls: error: {error}", file=sys.stderr)
            return 2
        return 0
    if args.out is None or (args.learner is None and not args.summary_only):
        parser.error("--out and --learner are required (--learner not with --summary-only)")
    try:
        overrides = dict(setting(item) for item in args.set)  # the CLI's KEY=VALUE parsing
    except argparse.ArgumentTypeError as error:
        print(f"crawler_falls: error: --set: {error}", file=sys.stderr)
        return 2
    try:
        if args.summary_only:
            stored = json.loads((args.out / "config.json").read_text())
            config, hparams = RunConfig(**stored["run"]), stored["hparams"]
            chosen, args.part_size = stored["trials"], stored["part_size"]
            overrides = None
        if args.part_size < 1 or args.jobs < 1:
            raise ValueError("--part-size and --jobs must be ≥ 1")
        if overrides is not None:
            chosen = sorted(set(args.only)) if args.only else list(range(args.trials))
            if not all(0 <= k < args.trials for k in chosen):
                raise ValueError(f"--only {args.only}: trials are 0..{args.trials - 1}")
            config = RunConfig(task="crawler", learner=args.learner, steps=args.steps, trials=args.trials,
                               seed=args.seed, hparams=overrides, window=args.window, workers=1,
                               greedy_steps=args.greedy_steps)
            hparams = Plan.resolve(config).hparams.to_dict()  # bad values raise here
            args.out.mkdir(parents=True, exist_ok=True)
            stored = args.out / "config.json"
            measured = {"run": asdict(config), "hparams": hparams, "trials": chosen, "part_size": args.part_size}
            if not stored.exists():
                write_json(stored, measured)
            if _identity(json.loads(stored.read_text())) != _identity(measured):
                raise ValueError(f"{args.out} holds parts of another run (its config.json differs)")
    except (ValueError, OSError, KeyError, TypeError, AttributeError) as error:
        print(f"crawler_falls: error: {error}", file=sys.stderr)
        return 2
    chunks = _chunks(chosen, args.part_size)
    todo = [] if args.summary_only else [c for c in chunks if not _part_path(args.out, c).exists()]
    if not any(_part_path(args.out, c).exists() for c in chunks) and not todo:
        print(f"crawler_falls: error: {args.out} holds no part yet", file=sys.stderr)
        return 2
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("forkserver")) as pool:
        for line in pool.map(_run_and_save, [config] * len(todo), todo,
                             [_part_path(args.out, c) for c in todo]):
            print(line, flush=True)
            report = _write_summary(args.out, chunks, config, hparams)  # after each part: what the parts so far hold
    report = _write_summary(args.out, chunks, config, hparams)
    greedy = report["greedy_reward"]
    print(f"{config.learner} seed {config.seed}: {report['trials_fallen']} of {len(report['trials_measured'])} trials fell"
          f"{'' if report['complete'] else f' ({len(chosen)} asked for)'}; "
          f"final {report['final_average_reward']['mean']:.4f} m/step" + (
              "" if greedy is None else
              f", greedy {greedy['mean']:.4f} ({greedy['trials_below_gait']} greedy controllers below {GAIT})"))
    for e in report["falls"]:
        print(f"  trial {e['trial']} at step {e['fall_window_end_step']}: peak {e['peak_before']:.4f}, "
              f"after {e['reward_after']:.4f}; KL per step max {max(e['kl_step_max']):.3g}, "
              f"per window {[round(x, 3) for x in e['kl_window']]}, Σ‖Δw‖ {[round(x, 2) for x in e['dw_sum']]}, "
              f"std {e['std_min'][-1]:.3g}–{e['std_max'][-1]:.3g}")
    pop = report["crawling_windows_percentiles"]
    if pop[MEASURES[0]][50] is not None:
        print("  crawling windows of steady trials (50/99/100th pct): " + ", ".join(
            f"{name} {pop[name][50]:.3g}/{pop[name][99]:.3g}/{pop[name][100]:.3g}" for name in MEASURES[:5]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
