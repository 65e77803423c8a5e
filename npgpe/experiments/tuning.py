"""The leaderboard's equal-budget tuning (docs/LEADERBOARD.md, "Tuning"): a 3 × 3 grid per method and
task, centred on the registered defaults, extended where its best point lies on an edge, and a choice
that sees the worst of the tuning trials.

A method's grid has two **axes**, each a hyper-parameter with three values a constant factor apart:

- the paper's online learners (``alpha`` and ``init_std``): α × 10^{−½, 0, ½} and σ₀ × {½, 1, 2};
- an episodic method on a continuing task: H ∈ {50, 100, 200} and its step parameter
  (:data:`TUNED_STEP`) × 10^{−½, 0, ½};
- an episodic method on an episodic task (the suite, ``gym:``), where a candidate is scored by one
  whole episode and H does nothing: its step parameter × 10^{−½, 0, ½} and its exploration
  (:data:`EXPLORATION`: ARS's ν, PGPE's σ₀, FD's perturbation std × {½, 1, 2}; for CMA-ES,
  sep-CMA-ES, SNES and xNES, whose step is σ₀ itself, the population λ₀ × {½, 1, 2}, λ₀ = 4 + ⌊3 ln n⌋).

**The choice** is the eligible point (its run finished, not diverged) with the highest lower quartile
of its trials' scores (``np.quantile(·, 0.25)``, linear): a rule that a point whose mean is carried by
a few lucky trials loses against one whose trials all do well (the mean let a tuned NPG(w) on the LQR
end with an unstable gain in 2 of 20 held-out runs). A trial without a score (an episodic trial in
which no episode ended) counts as the worst score of the method's tuning on that task. The score is
the final average reward on a continuing task; on an episodic one the greedy return (10 evaluation
episodes), since its training return is that of the perturbed policies, which would favour a small
exploration for the wrong reason.

**Extension rounds** (the same number, :data:`ROUNDS`, for every method and task, each point at the
same cost): after each round, along every axis on which the current best point lacks a neighbour
(its value × or ÷ the axis factor, the other values held), that neighbour is added, unless it lies
beyond the axis' stated bound. Each axis of a choice is then marked ``interior`` (both neighbours
evaluated and not better), ``edge: bound`` (a neighbour is beyond the bound) or ``edge: rounds``
(the rounds ran out).

**The reduced grid** (``around``: a method's choice at another budget, e.g. the 20 000-step table for
the 100 000-step tuning, where a point costs five times as much): the step axis alone, on its three
lattice points around the chosen step, the other axis held at its choice; the same extension rounds
along the step axis. The same for every method: the step is the parameter whose best value moves with
the horizon (docs/HORIZON.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

#: The initial factors around the registered default: half a decade either side for a step size, ×2
#: either side for an exploration scale, H and λ.
STEP_FACTORS = (10 ** -0.5, 1.0, 10 ** 0.5)
STD_FACTORS = (0.5, 1.0, 2.0)
EPISODE_LENGTHS = (50, 100, 200)  # H, on a continuing task
TUNED_STEP = {"ars": "step_size", "pgpe": "mean_rate", "cma-es": "init_std", "sep-cma-es": "init_std",
              "snes": "init_std", "xnes": "init_std", "fd": "step_size"}
#: An episodic method's second axis on an episodic task.
EXPLORATION = {"ars": "noise", "pgpe": "init_std", "fd": "perturbation_std", "cma-es": "population",
               "sep-cma-es": "population", "snes": "population", "xnes": "population"}
#: Extension rounds after the 3 × 3 grid, the same for every method.
ROUNDS = 2
#: The stated bounds: a real parameter stays within two decades of its default (no grid here reaches
#: that: 3 half-decade steps from the centre are 1.5 decades), H within [10, 1000] steps, λ within
#: [2, 16 λ₀].
DECADES = 2
HORIZON_BOUNDS = (10, 1000)
QUANTILE = 0.25


@dataclass(frozen=True)
class Axis:
    """One tuned hyper-parameter on a geometric lattice: the values centre × factor^k (rounded to 4
    significant digits, or to the nearest integer, halves up), the grid's k in ``steps``, and the
    stated bounds. Neighbours are lattice neighbours, so a rounded value's neighbour is the grid value
    next to it (17 × 2⁻¹ rounds to 9, and 9's upper neighbour is 17 again, not 18)."""

    key: str
    centre: float
    factor: float
    low: float
    high: float
    integer: bool = False
    steps: tuple = (-1, 0, 1)
    digits: int = 4

    def rounded(self, value: float):
        return int(math.floor(value + 0.5)) if self.integer else float(f"{value:.{self.digits}g}")

    def at(self, k: int):
        return self.rounded(self.centre * self.factor ** k)

    @property
    def values(self) -> tuple:
        return tuple(self.at(k) for k in self.steps)

    def index(self, value) -> int | None:
        """The lattice k of ``value`` (None: not a lattice value)."""
        return next((k for k in range(-60, 61) if _same(self.at(k), value)), None)

    def contains(self, value) -> bool:
        """Whether ``value`` lies within the stated bounds (a lattice value rounded to its digits counts as
        on a bound it lies within 1e-9 of)."""
        return self.low * (1 - 1e-9) <= value <= self.high * (1 + 1e-9)

    def neighbours(self, value) -> tuple:
        """(the lattice value below, the one above), each None when beyond the bound."""
        k = self.index(value)
        below, above = ((self.rounded(value / self.factor), self.rounded(value * self.factor)) if k is None
                        else (self.at(k - 1), self.at(k + 1)))
        return tuple(v if self.contains(v) else None for v in (below, above))


def axes(method: str, task: str) -> list[Axis]:
    """The two axes of ``method`` on ``task``; ValueError for a learner without a tuning grid."""
    import tasks as task_registry
    from npgpe.algorithms.generational import nes_population  # λ₀ = 4 + ⌊3 ln n⌋, the learners' own default
    from npgpe.training import controller_for, default_hparams

    defaults = default_hparams(method, task)

    def real(key, factors):
        centre = defaults[key]
        return Axis(key, centre, factors[2] / factors[1], centre * 10.0 ** -DECADES, centre * 10.0 ** DECADES)

    if "alpha" in defaults and "init_std" in defaults:
        return [real("init_std", STD_FACTORS), real("alpha", STEP_FACTORS)]
    if method not in TUNED_STEP:
        raise ValueError(f"--tune: no tuning grid for {method!r} (an online learner needs alpha and init_std; an "
                         f"episodic one an entry in npgpe.experiments.tuning.TUNED_STEP)")
    step = real(TUNED_STEP[method], STEP_FACTORS)
    if not task_registry.get(task).episodic:
        return [Axis("horizon", EPISODE_LENGTHS[1], 2.0, *HORIZON_BOUNDS, integer=True), step]
    key = EXPLORATION[method]
    if key != "population":
        return [step, real(key, STD_FACTORS)]
    base = defaults[key] or nes_population(controller_for(task).n_params)
    return [step, Axis(key, base, 2.0, 2, 16 * base, integer=True)]


def step_key(method: str) -> str:
    """The step-size parameter of ``method``: α for the paper's online learners, :data:`TUNED_STEP` else."""
    return TUNED_STEP.get(method, "alpha")


def plan(method: str, task: str, around: dict[str, Any] | None = None) -> tuple[list[Axis], dict[str, Any]]:
    """The axes tuned and the values held. Without ``around``: both axes of :func:`axes`, nothing held.
    With ``around`` (the method's values chosen at another budget; a value it lacks is the default): the
    reduced grid, the step axis on the lattice points k − 1, k, k + 1 of the chosen step, the other axis
    held at its chosen value."""
    both = axes(method, task)
    if around is None:
        return both, {}
    for axis in both:
        value = around.get(axis.key, axis.centre)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not axis.contains(value):
            raise ValueError(f"{method} on {task}: {axis.key} = {value!r} is not a number within the tuning's "
                             f"bounds [{axis.low:.4g}, {axis.high:.4g}]")
    key = step_key(method)
    step = next(axis for axis in both if axis.key == key)
    held = {axis.key: around.get(axis.key, axis.centre) for axis in both if axis.key != key}
    chosen = around.get(key, step.centre)
    k = step.index(chosen)
    centred = replace(step, steps=(k - 1, k, k + 1)) if k is not None else replace(step, centre=float(chosen))
    return [centred], held


def grid(method: str, task: str, around: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The initial points, the first axis varying slowest: the nine of the 3 × 3 grid (the fifth is the
    defaults), or the reduced grid's three around ``around`` (:func:`plan`); none beyond a bound."""
    tuned, held = plan(method, task, around)
    points = [dict(held)]
    for axis in tuned:
        points = [{**p, axis.key: v} for p in points for v in axis.values if axis.contains(v)]
    return points


def point_key(point: dict[str, Any]) -> str:
    return json.dumps(point, sort_keys=True)


def _same(a, b) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-3)


def extension(method: str, task: str, best: dict[str, Any], tried: list[dict[str, Any]],
              around: dict[str, Any] | None = None) -> tuple[list, dict]:
    """:func:`extend` on the tuned axes of ``method`` on ``task`` (:func:`plan`)."""
    return extend(plan(method, task, around)[0], best, tried)


def extend(grid_axes: list[Axis], best: dict[str, Any], tried: list[dict[str, Any]]) -> tuple[list, dict]:
    """The points to add around ``best`` (missing neighbours within bounds) and each axis' status now:
    ``interior``, ``edge: bound`` or ``edge`` (a neighbour not yet tried)."""
    new, status = [], {}
    for axis in grid_axes:
        others = {k: v for k, v in best.items() if k != axis.key}
        line = [p[axis.key] for p in tried if all(_same(p[k], v) for k, v in others.items())]
        state = "interior"
        for neighbour in axis.neighbours(best[axis.key]):
            if neighbour is None:
                state = "edge: bound"
            elif not any(_same(neighbour, v) for v in line):
                new.append({**best, axis.key: neighbour})
                state = "edge" if state == "interior" else state
        status[axis.key] = state
    return new, status


def lower_quartile(scores) -> float:
    with np.errstate(invalid="ignore"):  # every trial at −inf (a point whose runs all lack a score): NaN
        return float(np.quantile(np.asarray(scores, dtype=float), QUANTILE))


def lower_quartiles(points: list[dict[str, Any]]) -> list[float]:
    """Each point's lower quartile over its trials (``points``: {"scores": per-trial list, NaN for a trial
    without a score}), a trial without a score counted as the worst score of all the points' trials."""
    finite = [s for p in points for s in p["scores"] if np.isfinite(s)]
    worst = min(finite) if finite else -math.inf
    return [lower_quartile([s if np.isfinite(s) else worst for s in p["scores"]]) for p in points]


def select(points: list[dict[str, Any]]) -> int | None:
    """Index of the chosen point among ``points`` (each {"scores", "eligible": bool}): the eligible one
    with the highest :func:`lower_quartiles` value (the first of equals), or None when none is eligible."""
    values = lower_quartiles(points)
    eligible = [i for i, p in enumerate(points) if p["eligible"]]
    return max(eligible, key=lambda i: (values[i], -i)) if eligible else None
