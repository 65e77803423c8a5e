"""A bench read back and scored: the held-out seed and the greedy evaluation every cell is scored by, the
normalised score (score − low) / (reference − low) with its reference levels, the rule by which a cell's runs
*split*, and ``read_bench``, which reads one or several bench directories (``npgpe bench``'s,
tools/sb3_baselines.py's ``--bench``) back as one table for ``npgpe.experiments.leaderboard``.
``npgpe.experiments.bench`` runs the cells and re-exports these names.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

import tasks as task_registry
from npgpe.training.config import current_keys

#: Seeds. The project's tuning used seeds 0–99 (the LQR step-size sweep of docs/DESIGN.md, the
#: figures' tools), 1000 (tools/tune_crawler.py's tuning seed) and 2000 (its held-out check); the
#: leaderboard's tuning seed is :data:`TUNING_SEED` and its table comes from :data:`HELD_OUT_SEED`.
TUNING_SEED = 1000
HELD_OUT_SEED = 3000
#: Steps of the greedy evaluation of a continuing task, from its initial state (issue: "500 steps
#: from rest"); an episodic task (the suite, ``gym:``) keeps its own, 10 evaluation episodes.
GREEDY_STEPS = 500
#: The two scores of every run: the learning policy's over the last 10 % of the budget, the mean controller's.
SCORES = ("final", "greedy")
BENCH_FILE = "bench.json"
#: A run "ends stuck" when its normalised final score is below this (5 % of the way from w = 0 to the
#: reference; a diverged run counts, at −1).
STUCK = 0.05
#: A cell's runs *split* when at least this share of them ends on each side of :data:`STUCK` (2 of 20):
#: a method that sometimes learns and sometimes does not, whose IQM over 20 runs hangs on how many of
#: each it drew. ``--split-runs N`` gives such a cell N runs instead, the same rule for every method.
SPLIT_SHARE = 0.1


def greedy_steps(task: str) -> int:
    """The greedy evaluation's steps for ``task``: :data:`GREEDY_STEPS`, or −1 (the task's own) if episodic."""
    return -1 if task_registry.get(task).episodic else GREEDY_STEPS


def splits(final: np.ndarray) -> bool:
    """Whether a cell's runs split: at least :data:`SPLIT_SHARE` of its normalised final scores ``final``
    lie below :data:`STUCK` and at least as many at or above it."""
    final = np.asarray(final, dtype=float)
    stuck = int(np.sum(final < STUCK))
    return min(stuck, len(final) - stuck) >= SPLIT_SHARE * len(final)


def read_spec(out: str | os.PathLike) -> dict[str, Any]:
    """The spec a bench directory's invocations wrote (``bench.json``); {} when there is none or it cannot be read."""
    try:
        return json.loads((Path(out) / BENCH_FILE).read_text())
    except (OSError, ValueError):
        return {}


#: The reference level a task's scores are normalised by: the first of these its spec names (the
#: crawlers' and the LQR's optimum; the suite's published ARS return, tasks/gym.py).
REFERENCE_KEYS = ("empirical_optimum", "published_ars")


def reference_levels(task: str, seed: int = HELD_OUT_SEED, rows: int = 16) -> tuple[float, float]:
    """(low, reference) of ``task``: the greedy score of w = 0 (mean of ``rows`` evaluation streams of
    ``seed``; ``GREEDY_STEPS`` steps, or the task's own evaluation episodes on an episodic task) and the
    task's reference level (:data:`REFERENCE_KEYS`)."""
    from npgpe.training import controller_for, evaluate

    reference = task_registry.get(task).reference
    key = next((k for k in REFERENCE_KEYS if k in reference), None)
    if key is None:
        raise ValueError(f"task {task!r} has no reference level to normalise by (one of {', '.join(REFERENCE_KEYS)})")
    n_params = controller_for(task).n_params
    steps = greedy_steps(task)
    low = float(np.mean(evaluate(task, np.zeros((rows, n_params)), None if steps < 0 else steps, seed)))
    return low, float(reference[key])


def _read_one(out: str | os.PathLike) -> dict[str, Any]:
    """The bench's finished cells: {(task, budget, method): {"final", "greedy" (runs,), "curve" (runs,
    windows), "steps" (windows,), "diverged", "hparams"}} and the bench's spec; ValueError when ``out``
    holds no bench."""
    out = Path(out)
    try:
        with open(out / "results.csv", newline="") as handle:
            rows = [current_keys(row) for row in csv.DictReader(handle)]  # a bench written before a rename too
    except OSError as error:
        raise ValueError(f"--report {out}: no bench results there ({error.strerror or error})") from None
    spec = read_spec(out)
    if not rows or not spec:
        raise ValueError(f"--report {out}: no bench results there (results.csv and {BENCH_FILE} are written by "
                         f"`npgpe bench --out {out}`)")
    found, failed = {}, []
    for number, row in enumerate(rows, start=2):  # line 1 is the header
        try:
            key = (row["task"], int(row["steps"]), row["learner"])
            status, reason, run_dir = row["status"], row["reason"], row["run_dir"]
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"--report {out}: results.csv line {number} is malformed ({type(error).__name__}: "
                             f"{error})") from None
        if status != "done":
            failed.append((*key, reason))
            continue
        run_dir = out / run_dir
        try:
            result = json.loads((run_dir / "result.json").read_text())
            with np.load(run_dir / "curves.npz", allow_pickle=False) as curves:
                curve, steps = curves["window_reward"], curves["steps"]
            cell = {"final": np.asarray(result["final_average_reward_per_trial"], dtype=float),
                    "greedy": np.asarray(result["greedy_average_reward_per_trial"], dtype=float),
                    "curve": np.asarray(curve, dtype=float), "steps": np.asarray(steps),
                    "diverged": bool(result["diverged"] or result["invalid_physics"]),
                    "why": _why_stopped(result), "hparams": result["hparams"],
                    # the compute axis (result.json since runs measure it; None before)
                    "cpu_per_step": result.get("cpu_seconds_per_trial_step"),
                    "wall_seconds": result.get("wall_seconds")}
        except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as error:
            raise ValueError(f"--report {out}: cannot read {run_dir}: {type(error).__name__}: {error}") from None
        if key not in found:
            found[key] = cell
            continue
        found[key], stopped = _larger(found[key], cell, out, key)
        if stopped:
            failed.append((*key, stopped))
    # a failed rerun with more runs (--split-runs) of a cell that is there: reported apart, not as missing
    split_failed = [f for f in failed if f[:3] in found]
    # the cells of an invocation that has not ended (its spec's "pending") with no row: a bench stopped
    # before it ran them (the same command runs them)
    tried = set(found) | {f[:3] for f in failed}
    not_run = [(t, int(b), m) for t, m, b in spec.get("pending", []) if (t, int(b), m) not in tried]
    return {"cells": found, "failed": [f for f in failed if f[:3] not in found], "split_failed": split_failed,
            "not_run": not_run, "spec": spec}


def _why_stopped(result: dict[str, Any]) -> str:
    """Why a finished cell's runs stopped early ('' when they ran to the budget)."""
    if result.get("invalid_physics"):
        where = result["invalid_physics"]
        return f"invalid physics in trial {where.get('trial')} at step {where.get('step')}"
    why = result.get("stop_reason") or result.get("reason")  # result.json's key; "reason" before it was renamed
    return str(why or "a trial diverged") if result.get("diverged") else ""


def _larger(one: dict[str, Any], other: dict[str, Any], out: Path, key: tuple) -> tuple[dict[str, Any], str]:
    """Of two cells of one method, task and budget (a cell whose runs split and its rerun with more runs,
    ``--split-runs``), the one with more runs, once the first runs of both are checked to be the same; and
    '' — or, for a rerun written before a trial stopped alone (then one stopping trial stopped them all, so
    its first runs are no longer the first cell's), the first cell and why the rerun stopped."""
    small, large = sorted((one, other), key=lambda c: len(c["final"]))
    n = len(small["final"])
    same = small["hparams"] == large["hparams"] and all(
        np.array_equal(small[s], large[s][:n], equal_nan=True) for s in SCORES)
    if not same and large["diverged"] and not small["diverged"] and small["hparams"] == large["hparams"]:
        return small, f"the rerun with {len(large['final'])} runs stopped: {large['why']}"
    if not same:
        task, budget, method = key
        raise ValueError(f"--report {out}: the cells of {task}/{method} at {budget} with {n} and "
                         f"{len(large['final'])} runs differ in their first {n} runs")
    return large, ""


def read_bench(out: str | os.PathLike | list) -> dict[str, Any]:
    """The finished cells of one bench directory, or of several read as one (e.g. ``npgpe bench``'s and
    tools/sb3_baselines.py's ``--bench``): {(task, budget, method): {"final", "greedy" (runs,), "curve"
    (runs, windows), "steps" (windows,), "diverged", "hparams"}}, the failed cells, the cells of a spec not
    run yet (``not_run``: a bench stopped before them) and the merged spec;
    ValueError when a directory holds no bench, when two hold the same cell, or when they were scored
    differently (held-out seed, greedy steps)."""
    outs = [out] if isinstance(out, (str, os.PathLike)) else list(out)
    if not outs:
        raise ValueError("--report needs a bench directory")
    parts = [_read_one(o) for o in outs]
    cells, failed, split_failed, not_run = {}, [], [], []
    spec: dict[str, Any] = {"tasks": [], "methods": [], "budgets": [], "runs": [], "hparams": {}, "invocations": []}
    for o, part in zip(outs, parts):
        twice = sorted(set(cells) & set(part["cells"]))
        if twice:
            raise ValueError(f"--report: {o} holds cells another directory holds too: "
                             + ", ".join(f"{t}/{m} at {b}" for t, b, m in twice))
        cells.update(part["cells"])
        failed += part["failed"]
        split_failed += part["split_failed"]
        not_run += part["not_run"]
        theirs = part["spec"]
        for key in ("seed", "greedy_steps"):
            if spec.setdefault(key, theirs.get(key)) != theirs.get(key):
                raise ValueError(f"--report: {o} was scored with {key} {theirs.get(key)}, the others with {spec[key]}")
        for key in ("tasks", "methods", "budgets"):
            spec[key] += [v for v in theirs.get(key, []) if v not in spec[key]]
        spec["runs"].append(theirs.get("runs"))
        spec.setdefault("untuned_tasks", []).extend(t for t in theirs.get("untuned_tasks", [])
                                                    if t not in spec["untuned_tasks"])
        if theirs.get("split_runs"):
            spec.setdefault("split_runs", []).append(theirs["split_runs"])
            spec.setdefault("split", []).extend(theirs.get("split", []))
        for task, methods in theirs.get("hparams", {}).items():
            spec["hparams"].setdefault(task, {}).update(methods)
            for budget in theirs.get("budgets", []):  # a table per budget: each may be tuned at its own
                spec.setdefault("hparams_by_budget", {}).setdefault(budget, {}).setdefault(task, {}).update(methods)
        spec["invocations"] += theirs.get("invocations", [])
    not_run = [key for key in dict.fromkeys(not_run) if key not in cells]  # another directory may hold it
    counts = sorted({r for r in spec["runs"] if r is not None}, reverse=True)
    spec["runs"] = counts[0] if len(counts) == 1 else " or ".join(map(str, counts))  # each table's runs column
    if "split_runs" in spec:
        spec["split_runs"] = " or ".join(map(str, sorted(set(spec["split_runs"]), reverse=True)))
    return {"cells": cells, "failed": failed, "split_failed": split_failed, "not_run": not_run, "spec": spec}


def normalised(values: np.ndarray, low: float, optimum: float) -> np.ndarray:
    """(score − low) / (optimum − low); a non-finite score (a diverged run) counts as −1, below
    anything a finite run scored in practice, and is counted in the table."""
    scaled = (np.asarray(values, dtype=float) - low) / (optimum - low)
    return np.where(np.isfinite(scaled), scaled, -1.0)


__all__ = ["BENCH_FILE", "GREEDY_STEPS", "HELD_OUT_SEED", "REFERENCE_KEYS", "SCORES", "SPLIT_SHARE", "STUCK", "TUNING_SEED", "greedy_steps", "normalised", "read_bench", "read_spec", "reference_levels", "splits"]
