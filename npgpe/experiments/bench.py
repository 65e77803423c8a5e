"""The leaderboard's bench: every method on every task at equal budgets of agent steps, its runs on
held-out seeds, then its statistics with rliable (Agarwal et al., NeurIPS 2021).

    npgpe bench --tasks crawler,crawler3,lqr --methods all --budget 20000 --seeds 20 --out DIR
    npgpe bench --report DIR                       # docs/LEADERBOARD.md's results and its figures
    npgpe bench --tune --tasks crawler,crawler3,lqr --methods all --budget 20000 --seeds 4 --out DIR
                                                   # the equal-budget tuning: DIR/hparams.json

A cell is one ``npgpe.train`` run of one method on one task at one budget holding the N runs as its
K = N trials, all from the held-out seed :data:`HELD_OUT_SEED`. The runs are independent (trial k
draws from the k-th child of ``SeedSequence(seed)``, the same child whatever K is) and step together
along the trial axis, the batched path every learner shares (docs/results/throughput.json: at K = 10
training costs 0.84 of the raw physics' time against 0.63 at K = 1). The cells go through
``npgpe.experiments.sweep.run_sweep``: resumable by config hash (a finished cell is never rerun), a progress bar over
trial-steps, ``results.csv`` and one directory per cell (``cells/TASK-METHOD-seedS-ID/``).

Scores, per run (trial): ``final`` is the learning policy's average reward over the last 10 % of the
budget; ``greedy`` the mean controller's average reward over :data:`GREEDY_STEPS` steps from the
task's initial state (``npgpe.evaluate``, no exploration), the same function for every method.
Both are normalised per task as (score − low) / (optimum − low): ``optimum`` the task's reference
(the crawler's empirical optimum, the LQR's reward under the Riccati gain, a suite task's published
ARS return), ``low`` the greedy score
of the zero controller w = 0 where every learner starts, so 0 is "learnt nothing" and 1 "reached the
optimum" on every task (a plain score / optimum would invert on the LQR, whose rewards are negative).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

import tasks as task_registry
from npgpe.experiments import sweep, tuning
# the scoring protocol (its constants are read there: STUCK and SPLIT_SHARE live in scoring alone)
from npgpe.experiments.scoring import (BENCH_FILE, GREEDY_STEPS, HELD_OUT_SEED, SCORES, TUNING_SEED,
                                       greedy_steps, normalised, read_bench, read_spec, reference_levels,
                                       splits)
from npgpe.training import writer_lock

#: Registered learners that are variants built for one study (docs/VARIANTS.md), not a method a user
#: would pick instead of NPG(w): left out of ``--methods all`` (name them to include them).
STUDY_VARIANTS = ("npg-w-bounded", "npg-w-episodic", "npg-w-episodic-sym", "npg-w-lowrank")
#: The method whose probability of improvement over each other method is reported.
REFERENCE_METHOD = "npg-w"
#: The tuning grid and its choice live in npgpe.experiments.tuning (docs/LEADERBOARD.md, "Tuning").
STEP_FACTORS, STD_FACTORS, EPISODE_LENGTHS = tuning.STEP_FACTORS, tuning.STD_FACTORS, tuning.EPISODE_LENGTHS
TUNED_STEP = tuning.TUNED_STEP
TUNE_FILE = "hparams.json"
DEFAULT_HPARAMS = Path(__file__).resolve().parents[2] / "docs" / "results" / "leaderboard_hparams.json"


# ----------------------------------------------------------------------------- the cells
def all_methods() -> list[str]:
    """``--methods all``: every registered learner, aliases and :data:`STUDY_VARIANTS` left out."""
    from npgpe.algorithms import learner_names

    return [name for name in learner_names(aliases=False) if name not in STUDY_VARIANTS]


def parse_methods(text: str) -> list[str]:
    from npgpe.algorithms import learner_names

    return all_methods() if str(text).strip() == "all" else sweep.parse_names(text, "--methods", list(learner_names()))


def parse_budgets(text: str) -> list[int]:
    try:
        budgets = [int(part) for part in str(text).split(",")]
    except ValueError:
        raise ValueError(f"--budget expects positive integers (agent steps per run), e.g. 20000,100000; "
                         f"got {text!r}") from None
    if min(budgets) < 1 or len(set(budgets)) != len(budgets):
        raise ValueError(f"--budget expects distinct positive integers, got {text!r}")
    return budgets


def load_hparams(path: str | os.PathLike | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """The table of tuned hyper-parameters: task → method → {key: value}. A method the table leaves
    out trains with the registered defaults (the learner's, updated by the task's learner_defaults)."""
    path = Path(path) if path is not None else DEFAULT_HPARAMS
    try:
        table = json.loads(path.read_text())
    except OSError as error:
        raise ValueError(f"--hparams {path}: {error.strerror or error}") from None
    except ValueError as error:
        raise ValueError(f"--hparams {path} is not valid JSON: {error}") from None
    if not isinstance(table, dict) or not isinstance(table.get("tasks", {}), dict):
        raise ValueError(f"--hparams {path}: expected an object with a 'tasks' object")
    values = {}
    for task, methods in table.get("tasks", {}).items():
        if not isinstance(methods, dict):
            raise ValueError(f"--hparams {path}: tasks.{task} must be an object of methods")
        values[task] = {}
        for method, entry in methods.items():
            if not isinstance(entry, dict) or not isinstance(entry.get("hparams", {}), dict):
                raise ValueError(f"--hparams {path}: tasks.{task}.{method} must hold an 'hparams' object")
            values[task][method] = dict(entry.get("hparams", {}))
    return values


def cells(task_names: list[str], methods: list[str], budgets: list[int], runs: int,
          hparams: dict[str, dict[str, dict[str, Any]]]) -> list:
    """One RunConfig per task × budget × method: ``runs`` trials from the held-out seed."""

    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"--seeds must be a positive integer (runs per method and task), got {runs!r}")
    return [sweep.make_config(task=task, learner=method, steps=budget, trials=runs, seed=HELD_OUT_SEED,
                        hparams=hparams.get(task, {}).get(method, {}), greedy_steps=greedy_steps(task))
            for task in task_names for budget in budgets for method in methods]


def run_bench(task_names: str, methods: str, budgets: str, runs: int, out: str | os.PathLike, *,
        hparams_file: str | os.PathLike | None = None, split_runs: int | None = None, address: str | None = None,
        num_cpus: int | None = None, retries: int = 2, progress: bool = False) -> dict[str, Any]:
    """Run the bench's missing cells into ``out`` (``npgpe.experiments.sweep.run_sweep``); then, with
    ``split_runs`` and every cell done, each cell whose runs split (:func:`splits`) once more with that many runs (its first
    ``runs`` are the same runs, bit for bit; the report reads the larger cell). ValueError on bad input,
    before anything is written. Appends this invocation (cells run, wall time) to ``out/bench.json``."""

    chosen_tasks = sweep.parse_names(task_names, "--tasks", list(task_registry.names()))
    chosen = parse_methods(methods)
    chosen_budgets = parse_budgets(budgets)
    hparams = load_hparams(hparams_file)
    configs = cells(chosen_tasks, chosen, chosen_budgets, runs, hparams)
    if split_runs is not None and (isinstance(split_runs, bool) or not isinstance(split_runs, int)
                                   or split_runs <= runs):
        raise ValueError(f"--split-runs must be an integer above --seeds ({runs}), got {split_runs!r}")
    out = Path(out)
    sweep.validate_cells(configs)
    sweep.prepare_out(out)
    with writer_lock.held(out):  # from reading bench.json to writing it (the sweep inside takes it again)
        previous = read_spec(out)
        # the spec before any cell runs, with the cells still to run, so that --report reads a bench stopped
        # before it ends; restored where the sweep refuses its input
        _write_invocation(out, previous, None, chosen_tasks, chosen, chosen_budgets, runs, hparams, num_cpus,
                          split_runs, previous.get("split", []), pending=[[c.task, c.learner, c.steps] for c in configs])
        try:
            report = sweep.run_sweep(configs, out, address=address, num_cpus=num_cpus, retries=retries,
                                     swept_keys=[], progress=progress)
        except ValueError:
            _restore_spec(out, previous)
            raise
        # once every first cell is done (a failed one is the same command's to rerun, not this step's)
        more = _split_cells(configs, report["rows"], out, split_runs) if split_runs and not report["failed"] else []
        if more:  # the first cells again (all reused) beside the larger ones, so that results.csv holds both
            first, report = report, sweep.run_sweep(configs + more, out, address=address, num_cpus=num_cpus,
                                                    retries=retries, swept_keys=[], progress=progress)
            wall = first["wall_seconds"] + report["wall_seconds"]
            report["trial_steps_per_second"] = (first["trial_steps_per_second"] * first["wall_seconds"]
                                                + report["trial_steps_per_second"] * report["wall_seconds"]) / wall
            report["wall_seconds"], report["ran"] = wall, first["ran"] + report["ran"]
            report["reused"] -= len(first["ran"])
        report["untuned"] = [t for t in chosen_tasks if t not in hparams]
        _write_invocation(out, previous, report, chosen_tasks, chosen, chosen_budgets, runs, hparams, num_cpus,
                          split_runs, [cell_key(c) for c in more])
    return report


def cell_key(config) -> str:
    """A cell's name in the bench's tables: TASK/METHOD at BUDGET."""
    return f"{config.task}/{config.learner} at {config.steps}"


def _split_cells(configs: list, rows: list[dict[str, Any]], out: Path, split_runs: int) -> list:
    """The configs of the cells whose finished runs split, with ``split_runs`` trials."""
    levels: dict[str, tuple[float, float]] = {}
    more = []
    for config, row in zip(configs, rows):
        if row["status"] != "done":
            continue
        final = _row_scores(row, "final", out)
        if config.task not in levels:
            levels[config.task] = reference_levels(config.task)
        if splits(normalised(final, *levels[config.task])):
            more.append(sweep.make_config(**{**config.to_json(), "trials": split_runs}))
    return more


def _restore_spec(out: Path, previous: dict[str, Any]) -> None:
    """``out/bench.json`` back as it was before this invocation (none: removed)."""
    from npgpe.training.rundir import write_json

    if previous:
        write_json(out / BENCH_FILE, previous)
    else:
        (out / BENCH_FILE).unlink(missing_ok=True)


def _write_invocation(out: Path, previous, report, chosen_tasks, chosen, chosen_budgets, runs, hparams,
                      num_cpus, split_runs=None, split=(), pending=None) -> None:
    """``out/bench.json``: the bench's spec and its invocations, the earlier ones and this one (``report``;
    None: before it has run, with ``pending``, the [task, method, budget] of its cells, which a report of
    the bench stopped midway names where they have no row)."""
    from npgpe.training.rundir import write_json

    invocations = [*previous.get("invocations", []),
                   *([] if report is None else [
                       {"cells_ran": len(report["ran"]), "cells_reused": report["reused"],
                        "wall_seconds": report["wall_seconds"], "trial_steps_per_second": report["trial_steps_per_second"],
                        "num_cpus": num_cpus or os.cpu_count()}])]
    spec = {"tasks": chosen_tasks, "methods": chosen, "budgets": chosen_budgets, "runs": runs,
            "seed": HELD_OUT_SEED, "greedy_steps": GREEDY_STEPS, "hparams": hparams, "invocations": invocations}
    if split_runs:
        spec.update(split_runs=split_runs, split=list(split))
    if pending:
        spec["pending"] = pending
    untuned = [t for t in chosen_tasks if t not in hparams]
    if untuned:  # tasks whose cells ran the registered defaults: the table had none for them
        spec["untuned_tasks"] = untuned
    write_json(out / BENCH_FILE, spec)


# ----------------------------------------------------------------------------- the equal-budget tuning
def tuning_grid(method: str, task: str, around: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The initial tuning points of ``method`` on ``task`` (``npgpe.experiments.tuning.grid``): the nine of
    the 3 × 3 grid, or the reduced grid's three around ``around``, the method's values chosen at another budget."""
    return tuning.grid(method, task, around)


def tuning_score(task: str) -> str:
    """The score a tuning compares on ``task``: ``final`` on a continuing task, ``greedy`` on an episodic
    one (``npgpe.experiments.tuning``)."""
    return "greedy" if task_registry.get(task).episodic else "final"


def tune_cells(task_names: list[str], methods: list[str], budget: int, trials: int,
               points: dict[tuple[str, str], list[dict[str, Any]]] | None = None) -> list:
    """One RunConfig per task × method × grid point (``points``, default the initial grids): ``trials``
    trials of the tuning seed."""
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ValueError(f"--seeds must be a positive integer (tuning trials per grid point), got {trials!r}")
    return [sweep.make_config(task=task, learner=method, steps=budget, trials=trials, seed=TUNING_SEED,
                              hparams=point, greedy_steps=greedy_steps(task))
            for task in task_names for method in methods
            for point in (points[(task, method)] if points and (task, method) in points
                          else tuning_grid(method, task))]


def _per_trial(row: dict[str, Any], out: Path | None) -> bool:
    """Whether a tuning row's run directory (and so its per-trial scores) can be read."""
    return out is not None and bool(row.get("run_dir")) and (out / row["run_dir"] / "result.json").is_file()


def _row_scores(row: dict[str, Any], score: str, out: Path | None) -> list[float]:
    """The per-trial scores of a tuning row: from its run's result.json when there is one, else the row's
    mean (one number)."""
    if out is not None and row.get("run_dir"):
        try:
            stored = json.loads((out / row["run_dir"] / "result.json").read_text())
            return [float(v) for v in stored[f"{score}_average_reward_per_trial"]]
        except (OSError, ValueError, KeyError, TypeError):
            pass
    return [float(row.get(f"{score}_average_reward", math.nan))]


def _survived(row: dict[str, Any], out: Path | None) -> tuple[int, int]:
    """How long a diverged tuning cell ran: (finite windows of its curve, the step its stop names), for
    ranking points that all diverged; (0, 0) where neither can be read."""
    windows = step = 0
    if out is not None and row.get("run_dir"):
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            with np.load(out / row["run_dir"] / "curves.npz", allow_pickle=False) as curves:
                windows = int(np.isfinite(curves["window_reward"]).all(axis=0).sum())
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, AttributeError):
            stored = json.loads((out / row["run_dir"] / "result.json").read_text())
            where = (stored.get("invalid_physics") or {}).get("step")
            if where is None:
                found = re.search(r"step (\d+)", str(stored.get("stop_reason") or ""))
                where = found and found.group(1)
            step = int(where or 0)
    return windows, step


def _axes(status: dict[str, str], held, centre: dict[str, Any] | None, rounds_left: bool) -> dict[str, str]:
    """An entry's axes: each tuned one interior / edge (``edge: rounds`` once no round is left) / at a bound,
    each held one ``held`` (at the around table's value) or ``held: default``."""
    return {**{k: (v if v != "edge" else ("edge" if rounds_left else "edge: rounds")) for k, v in status.items()},
            **{k: "held" if k in (centre or {}) else "held: default" for k in held}}


def _centre(centres: dict[str, dict[str, dict[str, Any]]] | None, task: str, method: str) -> dict[str, Any] | None:
    """A method's values in an ``around`` table: None without a table (the 3 × 3 grid), {} for a method
    the table leaves out (the reduced grid around its defaults)."""
    return None if centres is None else centres.get(task, {}).get(method, {})


def _entry(task: str, method: str, members: list[dict[str, Any]], budget: int, trials: int, out: Path | None,
           rounds_left: bool, centre: dict[str, Any] | None) -> dict[str, Any]:
    """One method's entry of :func:`choose`'s table on one task, from its tuning rows."""
    tuned, held = tuning.plan(method, task, centre)
    swept = [axis.key for axis in tuned] + list(held)
    score = tuning_score(task)

    def point(row):  # the row's grid point: its swept values, out of all its hyper-parameters
        return {k: v for k, v in json.loads(row["hparams"]).items() if k in swept}

    scores = [_row_scores(r, score, out) for r in members]
    # a trial without a score (it stopped: it stops alone, its point's other trials keep theirs) counts as
    # the worst (tuning.select); a point is a choice with one trial scored, or, known only by its row's
    # mean, with that mean finite and nothing stopped
    candidates = [{"scores": trials_, "eligible": r["status"] == "done" and bool(np.isfinite(trials_).any())
                   and (_per_trial(r, out) or not r["diverged"])} for r, trials_ in zip(members, scores)]
    chosen = tuning.select(candidates)
    entry: dict[str, Any]
    if chosen is not None:
        best = members[chosen]
        value = tuning.lower_quartiles(candidates)[chosen]
        _, status = tuning.extension(method, task, point(best), [point(r) for r in members], centre)
        entry = {"hparams": point(best), f"tuning_{score}_lower_quartile": value,
                 "tuning_final_average_reward": float(best["final_average_reward"]),
                 "axes": _axes(status, held, centre, rounds_left),
                 "source": f"npgpe bench --tune: the best lower quartile of the {score} score over "
                           f"{trials} trials, of {len(members)} grid points x {budget} steps on seed {TUNING_SEED}"}
    elif any(r["status"] == "done" for r in members):
        # every point diverged: the one that ran longest, so that the extension rounds look beyond it as they
        # would beyond a best point (toward smaller steps, if that is where it lies), and the held-out runs
        # run there (and count as the worst where they diverge again), not at defaults that diverged too
        done = [r for r in members if r["status"] == "done"]
        survived = {id(r): _survived(r, out) for r in done}
        best = max(done, key=lambda r: survived[id(r)])
        _, status = tuning.extension(method, task, point(best), [point(r) for r in members], centre)
        entry = {"hparams": point(best), "all_diverged": True, "axes": _axes(status, held, centre, rounds_left),
                 "source": f"npgpe bench --tune: all {len(members)} grid points x {budget} steps on seed "
                           f"{TUNING_SEED} diverged; the one that ran longest ({survived[id(best)][1]} steps)"}
    else:
        entry = {"hparams": {}, "source": f"registered defaults: all {len(members)} tuning points failed "
                                          f"(seed {TUNING_SEED})"}
    entry["grid"] = {tuning.point_key(point(r)): (float(r[f"{score}_average_reward"]) if r["status"] == "done"
                                                  else None) for r in members}
    return entry


def choose(rows: list[dict[str, Any]], budget: int, trials: int, out: str | os.PathLike | None = None,
           rounds_left: bool = False, around: dict[str, dict[str, dict[str, Any]]] | None = None,
           around_source: str | None = None) -> dict[str, Any]:
    """The hyper-parameter table (``--hparams``' format) from a tuning's rows: for each task and method the
    eligible point (done, not diverged) with the highest lower quartile of its trials' scores
    (``npgpe.experiments.tuning.select``; per-trial scores read from ``out``'s run directories); a method
    with no eligible point keeps its registered defaults, and the table says so. Each entry marks its
    axes interior / edge; ``rounds_left`` says whether an ``edge`` may still be extended. ``around`` (task →
    method → values, read from ``around_source``): the tuning ran the reduced grid around those values
    (``npgpe.experiments.tuning.plan``), and each entry marks the axis it held ``held``."""
    out = Path(out) if out is not None else None
    table: dict[str, dict[str, Any]] = {}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["task"], row["learner"]), []).append(row)
    for (task, method), members in groups.items():
        table.setdefault(task, {})[method] = _entry(task, method, members, budget, trials, out, rounds_left,
                                                    _centre(around, task, method))
    shape = ("a 3 x 3 grid" if around is None else
             f"the reduced grid (the step axis alone, 3 points around the choice in {around_source}, the other "
             "axis held at it)")
    meta = {} if around is None else {"around": around_source}
    return {"description": "Hyper-parameters of the leaderboard's methods per task, chosen by `npgpe bench --tune` "
                           f"(docs/LEADERBOARD.md, 'Tuning'): every method had the same rule, {shape} and "
                           f"{tuning.ROUNDS} extension rounds, {trials} trials x {budget} agent steps per point on "
                           f"the tuning seed {TUNING_SEED}, the choice the best lower quartile of the trials' score "
                           "(final average reward on a continuing task, greedy return on an episodic one); "
                           "'grid' holds each point's mean score.",
            "tuning": {"seed": TUNING_SEED, "budget": budget, "trials": trials, "step_factors": list(STEP_FACTORS),
                       "std_factors": list(STD_FACTORS), "episode_lengths": list(EPISODE_LENGTHS),
                       "tuned_step": TUNED_STEP, "exploration": tuning.EXPLORATION, "rounds": tuning.ROUNDS,
                       "quantile": tuning.QUANTILE, **meta},
            "tasks": table}


def tune(task_names: str, methods: str, budget: str, trials: int, out: str | os.PathLike, *,
         around: str | os.PathLike | None = None, address: str | None = None, num_cpus: int | None = None,
         retries: int = 2, progress: bool = False) -> dict[str, Any]:
    """Run the tuning's missing cells into ``out``, the 3 × 3 grids (with ``around``, a table of choices at
    another budget as ``--hparams`` reads it: the reduced grids around them) and then up to ``tuning.ROUNDS``
    extension rounds (each from the choices so far; a rerun recomputes them from the finished cells and
    reruns nothing), and write the chosen table to ``out/hparams.json`` once every cell is done
    (``npgpe bench --hparams out/hparams.json`` then uses it); ValueError on bad input, before anything
    is written."""
    chosen_tasks = sweep.parse_names(task_names, "--tasks", list(task_registry.names()))
    chosen = parse_methods(methods)
    budgets = parse_budgets(budget)
    if len(budgets) != 1:
        raise ValueError(f"--tune takes one --budget (the budget the choice is for), got {budget!r}")
    centres = load_hparams(around) if around is not None else None
    points = {(task, method): tuning_grid(method, task, _centre(centres, task, method))
              for task in chosen_tasks for method in chosen}
    configs = tune_cells(chosen_tasks, chosen, budgets[0], trials, points)
    sweep.validate_cells(configs)
    sweep.prepare_out(Path(out))
    with writer_lock.held(out):  # through the writing of hparams.json
        for round_ in range(tuning.ROUNDS + 1):
            configs = tune_cells(chosen_tasks, chosen, budgets[0], trials, points)
            keys = sorted({key for config in configs for key in config.hparams})
            report = sweep.run_sweep(configs, out, address=address, num_cpus=num_cpus, retries=retries,
                                     swept_keys=keys, progress=progress)
            if report["failed"]:
                break
            table = choose(report["rows"], budgets[0], trials, out, rounds_left=round_ < tuning.ROUNDS,
                           around=centres, around_source=None if around is None else str(around))
            added = 0
            for (task, method), tried in points.items():
                best = table["tasks"][task][method]["hparams"]
                if best and round_ < tuning.ROUNDS:
                    new, _ = tuning.extension(method, task, best, tried, _centre(centres, task, method))
                    tried.extend(new)
                    added += len(new)
            if not added:
                break
        if not report["failed"]:
            from npgpe.training.rundir import write_json

            report["table"] = table
            write_json(Path(out) / TUNE_FILE, report["table"])
    return report


def format_choice(table: dict[str, Any]) -> str:
    lines = []
    for task, methods in table["tasks"].items():
        for method, entry in methods.items():
            value = next((v for k, v in entry.items() if k.endswith("_lower_quartile")), None)
            edges = ", ".join(f"{k}: {v}" for k, v in entry.get("axes", {}).items() if v != "interior")
            lines.append(f"{task:9s} {method:11s} {json.dumps(entry['hparams'], sort_keys=True):44s} "
                         f"{'' if value is None else f'{value:.5g}'}{f'  ({edges})' if edges else ''}")
    return "\n".join(lines)


__all__ = ["BENCH_FILE", "EPISODE_LENGTHS", "GREEDY_STEPS", "HELD_OUT_SEED", "REFERENCE_METHOD", "SCORES",
           "STD_FACTORS", "STEP_FACTORS", "STUDY_VARIANTS", "TUNED_STEP", "TUNING_SEED",
           "all_methods", "cell_key", "cells", "choose", "load_hparams", "normalised", "parse_budgets",
           "parse_methods", "read_bench", "reference_levels", "run_bench", "splits", "tune", "tune_cells",
           "tuning_grid", "tuning_score"]
