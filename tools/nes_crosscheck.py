"""Cross-check of npgpe's SNES and xNES against pypop7's implementations on standard test functions.

npgpe writes SNES (Schaul et al. 2011) and xNES (Glasmachers et al. 2010) in numpy from the papers'
equations (``npgpe.algorithms.episodic``); pypop7 (a maintained numpy library of population-based optimisers)
implements both from the same papers. Two checks, on the shifted sphere f(x) = Σ (x_i − 1)² and
Rosenbrock's function, in 5 and 10 dimensions, from mean 0 and step size 1:

1. Lockstep. npgpe's learner runs through ask/tell (H = 1, reward −f). After every generation
   pypop7's update is applied, with npgpe's samples and fitness values, (a) to npgpe's
   distribution before that generation ("one step": the equations) and (b) to pypop7's own
   distribution carried along from the start ("trajectory": the accumulated rounding). Reported:
   the largest differences over the generations of the means, relative to the search scale
   (‖Δμ‖ / max_i std_i), and of the covariance factors (‖ΔA‖_F / ‖A‖_F, A = diag σ for SNES,
   A = σB for xNES). The comparison stops where the scale falls below ``LOCKSTEP_SCALE`` of the
   mean's size (x − μ has lost that many digits); the trajectory's differences are taken over
   the generations in which pypop7's carried distribution stayed finite. The trajectory is a
   check for SNES only: pypop7's SNES takes the samples s, but its xNES takes the candidates x
   and recovers s = A⁻¹(x − μ) with its own μ. Its mean update μ + Σ_j u_j (x_j − μ) (Σ u_j = 0)
   keeps any difference δμ of the means for good while the scale shrinks, so δμ/σ grows as 1/σ
   and feeds back into A; the one-step comparison has no such feedback.
2. Independent runs. Each implementation with its own random numbers, ``--seeds`` seeds, the
   same budget of evaluations: the fraction of seeds whose sampled f fell below ``TARGET``, the
   median number of evaluations until it did, and the median best f sampled. The two should agree
   statistically, not bit for bit.

pypop7 is not a dependency of npgpe. Install it apart, without its dependencies (the modules used
need numpy, scipy and numba, which its package imports), then put that folder on the path:

    pip install --no-deps --target DIR pypop7==0.0.82 numba llvmlite
    PYTHONPATH=DIR:. python tools/nes_crosscheck.py [--seeds 10] [--methods snes xnes]
        [--cases sphere:5:2000 ...] [--out docs/results/nes_crosscheck.json]

(numba must support the installed numpy: the results below used numba 0.68.1 with numpy 2.4.6).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.algorithms import make_learner
from npgpe.training.rundir import write_json

ROOT = Path(__file__).resolve().parents[1]
TARGET = 1e-8  # a run counts as solved once it samples an f below this
BUDGET = {("sphere", 5): 2000, ("sphere", 10): 4000, ("rosenbrock", 5): 15_000, ("rosenbrock", 10): 25_000}
#: The lockstep comparison stops where the search scale falls below this fraction of the mean's size: there
#: pypop7's xNES, which recovers s = A⁻¹(x − μ) from the candidates, has lost that many digits in x − μ.
LOCKSTEP_SCALE = 1e-6


def sphere(x: np.ndarray) -> np.ndarray:
    """Σ (x_i − 1)², minimum 0 at x = 1 (shifted so that the start, x = 0, is not the optimum)."""
    return ((np.atleast_2d(x) - 1.0) ** 2).sum(axis=-1)


def rosenbrock(x: np.ndarray) -> np.ndarray:
    """Σ 100 (x_{i+1} − x_i²)² + (1 − x_i)², minimum 0 at x = 1."""
    x = np.atleast_2d(x)
    return (100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2).sum(axis=-1)


FUNCTIONS = {"sphere": sphere, "rosenbrock": rosenbrock}


class _ParameterSpace:
    n_controls, n_state = 1, 1

    def __init__(self, n: int):
        self.n_params = n


def _problem(f, n: int) -> dict:
    return {"fitness_function": lambda x: float(f(x)[0]), "ndim_problem": n,
            "lower_boundary": -5.0 * np.ones(n), "upper_boundary": 5.0 * np.ones(n)}


def _pypop7(method: str, f, n: int, seed: int, budget: int):
    from pypop7.optimizers.nes.snes import SNES
    from pypop7.optimizers.nes.xnes import XNES

    options = {"max_function_evaluations": budget, "seed_rng": seed, "mean": np.zeros(n), "sigma": 1.0,
               "verbose": False, "is_restart": False}
    return (SNES if method == "snes" else XNES)(_problem(f, n), options)


def _factor_npgpe(learner, method: str) -> np.ndarray:
    if method == "snes":
        return np.diag(learner.sigma[0])
    return learner.sigma[0] * learner.shape[0]


def _pypop7_state(learner, method: str):
    """npgpe's distribution in pypop7's variables: (mean, d) for SNES, (mean, a, a⁻¹, log det a) for xNES."""
    mean = learner.mean_params[0].copy()
    if method == "snes":
        return mean, learner.sigma[0].copy()
    a = learner.sigma[0] * learner.shape[0]
    return mean, a, np.linalg.inv(a), float(np.linalg.slogdet(a)[1])


def _update(reference, method: str, state, samples, candidates, y):
    if method == "snes":
        return reference._update_distribution(samples.copy(), y, *[np.copy(v) for v in state])
    return reference._update_distribution(candidates.copy(), y, *[np.copy(v) for v in state])


def _difference(learner, method: str, state, scale: float) -> tuple[float, float]:
    mean, factor = state[0], np.diag(state[1]) if method == "snes" else state[1]
    return (float(np.linalg.norm(learner.mean_params[0] - mean) / scale),
            float(np.linalg.norm(_factor_npgpe(learner, method) - factor) / np.linalg.norm(factor)))


def lockstep(method: str, f, n: int, budget: int, seed: int = 0) -> dict:
    """Per generation: pypop7's update from npgpe's state before it (one step), and pypop7's own state
    carried along from the start (trajectory), both fed npgpe's samples and fitness values."""
    learner = make_learner(method, _ParameterSpace(n), [np.random.default_rng(seed)], horizon=1, init_std=1.0)
    reference = _pypop7(method, f, n, seed, budget)
    reference.initialize()
    trajectory = _pypop7_state(learner, method)
    one_step = [0.0, 0.0]
    carried = [0.0, 0.0]
    generations = finite_generations = 0
    while (generations + 1) * learner.population_size <= budget:
        before = _pypop7_state(learner, method)
        samples, candidates, values = None, [], []
        for _ in range(learner.population_size):
            w = learner.ask()
            if samples is None:
                samples = learner.samples[0].copy()
            candidates.append(w[0])
            values.append(f(w)[0])
            learner.tell(-f(w))
        candidates, y = np.array(candidates), np.array(values)
        stepped = _update(reference, method, before, samples, candidates, y)
        trajectory = _update(reference, method, trajectory, samples, candidates, y)
        scale = learner.exploration_scale()[0].max()
        if scale < LOCKSTEP_SCALE * max(1.0, np.abs(learner.mean_params[0]).max()):
            break
        generations += 1
        one_step = np.maximum(one_step, _difference(learner, method, stepped, scale)).tolist()
        if all(np.all(np.isfinite(v)) for v in trajectory):
            carried = np.maximum(carried, _difference(learner, method, trajectory, scale)).tolist()
            finite_generations = generations
    return {"generations": generations, "trajectory_finite_generations": finite_generations,
            "one_step_mean_difference_per_scale": one_step[0],
            "one_step_relative_factor_difference": one_step[1], "trajectory_mean_difference_per_scale": carried[0],
            "trajectory_relative_factor_difference": carried[1]}


class _Counted:
    """f with the number of evaluations until the first value below TARGET, and the best value."""

    def __init__(self, f):
        self.f, self.evaluations, self.solved_at, self.best = f, 0, None, np.inf

    def __call__(self, x) -> np.ndarray:
        values = self.f(x)
        for value in values:
            self.evaluations += 1
            self.best = min(self.best, float(value))
            if self.solved_at is None and value < TARGET:
                self.solved_at = self.evaluations
        return values


def independent(method: str, f, n: int, budget: int, seeds: int) -> dict:
    """Best f sampled and evaluations to f < TARGET, each implementation with its own random numbers."""
    outcome = {"npgpe": [], "pypop7": []}
    for seed in range(seeds):
        counted = _Counted(f)
        learner = make_learner(method, _ParameterSpace(n), [np.random.default_rng(1000 + seed)], horizon=1,
                               init_std=1.0)
        evaluations = budget // learner.population_size * learner.population_size
        for _ in range(evaluations):
            learner.tell(-counted(learner.ask()))
        outcome["npgpe"].append(counted)
        counted = _Counted(f)
        _pypop7(method, counted, n, 2000 + seed, evaluations).optimize()
        outcome["pypop7"].append(counted)
    summary = {}
    for name, runs in outcome.items():
        solved = [r.solved_at for r in runs if r.solved_at is not None]
        summary[f"{name}_solved"] = len(solved) / len(runs)
        summary[f"{name}_median_evaluations_to_target"] = float(np.median(solved)) if len(solved) * 2 > len(runs) else None
        summary[f"{name}_median_best_f"] = float(np.median([r.best for r in runs]))
    return summary


def _case(text: str) -> tuple[tuple[str, int], int]:
    """FUNCTION:N:BUDGET, e.g. sphere:3:300."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in FUNCTIONS or not parts[1].isdigit() or not parts[2].isdigit() \
            or int(parts[1]) < 1 or int(parts[2]) < 1:
        raise argparse.ArgumentTypeError(f"--cases takes FUNCTION:N:BUDGET with FUNCTION one of "
                                         f"{', '.join(FUNCTIONS)}, N ≥ 1 and BUDGET ≥ 1, got {text!r}")
    return (parts[0], int(parts[1])), int(parts[2])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--methods", nargs="+", choices=("snes", "xnes"), default=["snes", "xnes"])
    parser.add_argument("--cases", type=_case, nargs="+", default=None, metavar="FUNCTION:N:BUDGET",
                        help="test functions, dimensions and evaluation budgets (default: "
                             + " ".join(f"{f}:{n}:{b}" for (f, n), b in BUDGET.items()) + ")")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/nes_crosscheck.json")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be positive, got {args.seeds}")
    cases = dict(args.cases) if args.cases else BUDGET
    import pypop7.optimizers.nes.snes  # noqa: F401  fail early, with the import error, when it is not installed

    rows, started = [], time.perf_counter()
    for method in args.methods:
        for (name, n), budget in cases.items():
            row = {"method": method, "function": name, "n": n, "budget": budget,
                   **lockstep(method, FUNCTIONS[name], n, budget), **independent(method, FUNCTIONS[name], n, budget, args.seeds)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, {"seeds": args.seeds, "target": TARGET, "rows": rows, "seconds": time.perf_counter() - started})
    print("\n| method | f | n | evaluations | generations compared | one step: ‖Δμ‖/scale | ‖ΔA‖/‖A‖ "
          "| trajectory: ‖Δμ‖/scale | ‖ΔA‖/‖A‖ | solved npgpe | pypop7 "
          "| median evaluations to target npgpe | pypop7 | median best f npgpe | pypop7 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        evaluations = [f"{r[k]:.0f}" if r[k] is not None else "—" for k in
                       ("npgpe_median_evaluations_to_target", "pypop7_median_evaluations_to_target")]
        generations = str(r["generations"]) + ("" if r["trajectory_finite_generations"] == r["generations"]
                                               else f" (trajectory finite for {r['trajectory_finite_generations']})")
        print(f"| {r['method']} | {r['function']} | {r['n']} | {r['budget']} | {generations} "
              f"| {r['one_step_mean_difference_per_scale']:.0e} | {r['one_step_relative_factor_difference']:.0e} "
              f"| {r['trajectory_mean_difference_per_scale']:.0e} | {r['trajectory_relative_factor_difference']:.0e} "
              f"| {r['npgpe_solved']:.2f} | {r['pypop7_solved']:.2f} | {evaluations[0]} | {evaluations[1]} "
              f"| {r['npgpe_median_best_f']:.1e} | {r['pypop7_median_best_f']:.1e} |")

if __name__ == "__main__":
    main()
