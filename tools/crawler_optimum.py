"""Empirical optimum of a crawler task for the paper's controller class, by CMA-ES.

The controller is the deterministic sigmoid perceptron of section 4.3,
u_i = σ(Σ_j s_j w_ij) with s = [o₁, …, o_n, 1]: n(n + 1) weights, 6 for the
two-link ``crawler`` and 12 for the three-link ``crawler3``, run from the task's
initial state without exploration. CMA-ES (pycma) minimises

    f(w) = −(mean reward per step over steps [transient, transient + T))

with restarts of growing population (IPOP-style), each restart from a fresh
random mean in the box |w| ≤ bound. A generation's candidates are rolled out
together: one trial of the task's batched ``CrawlerTrials`` per candidate (the
library's observation, action and reward functions, the same initial state as
training). The best solution found is then verified with a longer rollout, and
with the runner's own greedy evaluation (``greedy_average_reward``: 500 steps
from the initial state, no transient), so the number is comparable with the
``greedy_average_reward`` of a training run.

    python tools/crawler_optimum.py                       # writes docs/results/crawler_optimum.json
    python tools/crawler_optimum.py --task crawler3 --max-evals 12000 --evals-per-restart 3000 --seed 1
                            # writes docs/results/crawler3_optimum.json (seed 0: crawler3_optimum_seed0.json)
    python tools/crawler_optimum.py --max-evals 300 --out-json /tmp/o.json   # quick check

Output JSON: best_average_reward (m per step, from the long verification
rollout; the task's ``empirical_optimum`` reference), best_speed_m_per_s (= that
/ CONTROL_PERIOD), best_params (n(n + 1), row by row: w_1,· for the joint
nearest the body, then w_2,·, …), the short-objective
value, the greedy 500-step number, CMA-ES settings, evaluations used, seeds,
per-restart results, wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import tasks
from npgpe.training import controller_for
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("crawler", "crawler3")


def default_out(task: str) -> Path:
    return ROOT / "docs" / "results" / f"{task}_optimum.json"


def rollout(task: str, weights: np.ndarray, steps: int, transient: int = 0) -> np.ndarray:
    """Mean reward per step over steps [transient, transient + steps) for each row of ``weights`` (K, n):
    the runner's greedy rollout, one deterministic trial of ``task`` per row from its initial state."""
    from npgpe.training import greedy_rollout

    weights = np.atleast_2d(np.asarray(weights, dtype=float))
    # the crawler is deterministic: the generators only set the number of trials
    return greedy_rollout(task, weights, steps, [np.random.default_rng(0) for _ in weights], transient=transient)


def runner_greedy(task: str, weights: np.ndarray, greedy_steps: int = 500) -> np.ndarray:
    """The greedy evaluation every run is scored with (``npgpe.evaluate``) of each row of ``weights``."""
    from npgpe import evaluate

    return evaluate(task, np.atleast_2d(np.asarray(weights, dtype=float)), greedy_steps)


def optimise(args) -> dict:
    import cma


    controller = controller_for(args.task)
    n = controller.n_params
    started = time.perf_counter()
    seeds = np.random.SeedSequence(args.seed).generate_state(args.restarts).tolist()
    restarts = []
    evals = 0
    best = (math.inf, None)
    for i in range(args.restarts):
        if evals >= args.max_evals:
            break
        popsize = args.popsize * 2 ** i if args.ipop else args.popsize
        rng = np.random.default_rng(seeds[i])
        x0 = rng.uniform(-args.x0_range, args.x0_range, n)
        budget = min(args.max_evals - evals, args.evals_per_restart)
        opts = cma.CMAOptions()
        opts.set({"popsize": popsize, "bounds": [-args.bound, args.bound], "seed": int(seeds[i]) % (2 ** 31 - 1) + 1,
                  "maxfevals": budget, "verbose": -9, "tolfun": args.tolfun, "tolx": 1e-4,
                  "tolflatfitness": args.tolflat})
        es = cma.CMAEvolutionStrategy(x0, args.sigma0, opts)
        used = 0
        t0 = time.perf_counter()
        while not es.stop():
            xs = es.ask()
            f = -rollout(args.task, np.array(xs), args.steps, args.transient)
            es.tell(xs, f.tolist())
            used += len(xs)
            j = int(np.argmin(f))
            if f[j] < best[0]:
                best = (float(f[j]), np.array(xs[j]))
        evals += used
        xbest = np.asarray(es.result.xbest)
        restarts.append({
            "restart": i, "seed": int(seeds[i]), "popsize": popsize, "x0": x0.tolist(),
            "evaluations": used, "iterations": int(es.result.iterations),
            "best_objective_reward": -float(es.result.fbest), "best_params": xbest.tolist(),
            "stop": {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in es.stop().items()},
            "wall_seconds": time.perf_counter() - t0,
        })
        print(f"restart {i}: popsize {popsize}, {used} evals, best {-es.result.fbest:.5f} m/step "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)

    w = best[1]
    verify = float(rollout(args.task, w[None], args.verify_steps, args.transient)[0])
    verify_from_0 = float(rollout(args.task, w[None], args.verify_steps, 0)[0])
    greedy = float(runner_greedy(args.task, w[None])[0])
    zero = float(rollout(args.task, np.zeros((1, n)), args.steps, args.transient)[0])
    CONTROL_PERIOD = tasks.get(args.task).control_period

    joints = controller.n_controls
    observations = ", ".join(f"o{j + 1}" for j in range(controller.n_state - 1))
    return {
        "task": args.task,
        "description": f"Empirical optimum of the {args.task} task for the sigmoid-perceptron controller "
                       f"u_i = sigmoid(sum_j s_j w_ij), s = [{observations}, 1], deterministic (mean controller, "
                       "no exploration) from the task's initial state, found by CMA-ES (pycma).",
        "best_average_reward": verify,
        "best_average_reward_units": "m per agent step (0.2 s)",
        "best_speed_m_per_s": verify / CONTROL_PERIOD,
        "best_params": w.tolist(),
        "best_params_layout": "row by row: [" + ", ".join(f"w_{i + 1},{s}" for i in range(joints)
                                                        for s in [*observations.split(", "), "bias"])
                              + "]; joint 1 nearest the body",
        "objective_average_reward": -best[0],
        "verification": {
            "steps": args.verify_steps, "transient": args.transient, "average_reward": verify,
            "average_reward_from_step_0": verify_from_0,
            "runner_greedy_average_reward_500_steps": greedy,
        },
        "zero_controller_average_reward": zero,
        "evaluation": {"steps": args.steps, "transient": args.transient,
                       "objective": "-(mean reward per step over steps [transient, transient + steps))"},
        "cma_es": {"package": "cma " + __import__("cma").__version__, "sigma0": args.sigma0,
                   "bounds": [-args.bound, args.bound], "base_popsize": args.popsize, "ipop": args.ipop,
                   "restarts_run": len(restarts), "restarts_max": args.restarts,
                   "evals_per_restart_max": args.evals_per_restart, "x0": f"uniform(-{args.x0_range}, "
                   f"{args.x0_range}) per restart", "tolfun": args.tolfun, "tolflatfitness": args.tolflat},
        "evaluations_used": evals,
        "seed": args.seed,
        "restart_seeds": [r["seed"] for r in restarts],
        "restarts": restarts,
        "wall_seconds": time.perf_counter() - started,
        "python": platform.python_version(),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=TASKS, default="crawler")
    p.add_argument("--steps", type=int, default=300, help="agent steps averaged per evaluation (default 300)")
    p.add_argument("--transient", type=int, default=20, help="agent steps skipped before averaging (default 20)")
    p.add_argument("--verify-steps", type=int, default=2000, help="steps of the verification rollout")
    p.add_argument("--sigma0", type=float, default=4.0)
    p.add_argument("--bound", type=float, default=20.0, help="box bound |w_ij| <= bound")
    p.add_argument("--x0-range", type=float, default=5.0, help="restart means uniform in [-x0_range, x0_range]^n")
    p.add_argument("--popsize", type=int, default=12, help="popsize of the first restart")
    p.add_argument("--no-ipop", dest="ipop", action="store_false", help="keep popsize fixed over restarts")
    p.add_argument("--restarts", type=int, default=6)
    p.add_argument("--evals-per-restart", type=int, default=1500)
    p.add_argument("--max-evals", type=int, default=6000, help="total evaluation budget")
    p.add_argument("--tolfun", type=float, default=1e-7)
    p.add_argument("--tolflat", type=int, default=10, help="pycma tolflatfitness (iterations)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-json", type=Path, default=None, help="default docs/results/TASK_optimum.json")
    args = p.parse_args(argv)
    args.out_json = args.out_json or default_out(args.task)
    result = optimise(args)
    args.out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out_json, result)
    print(f"best {result['best_average_reward']:.5f} m/step = {result['best_speed_m_per_s']:.4f} m/s over "
          f"{args.verify_steps} steps (objective {result['objective_average_reward']:.5f}; runner greedy "
          f"{result['verification']['runner_greedy_average_reward_500_steps']:.5f}); params "
          f"{np.round(result['best_params'], 3).tolist()}; {result['evaluations_used']} evals, "
          f"{result['wall_seconds']:.0f} s -> {args.out_json}")


if __name__ == "__main__":
    main()
