"""Scale pilot of the leaderboard's episodic methods on the crawler: where to centre their tuning grid.

The episodic methods' registered defaults are generic (the papers' settings, placeholders tuned on
nothing), and on the crawler they sit on a plateau: random controllers w ~ N(0, σ²I) do not move the
robot for σ ≤ 4, some do at σ = 10, and the empirical optimum lies at |w_ij| up to 20
(tools/crawler_plateau.py, tools/crawler_optimum.py). A 3 × 3 grid of half-decade steps around the
generic defaults never leaves the plateau. This pilot finds the scale of the parameter space each
method needs, with the same budget for every method: the same four initial exploration spreads
(the std of the first candidates around w = 0: σ₀, ARS's ν, FD's perturbation std) ∈ {0.5, 1.58, 5,
15.8} × 4 trials × 20 000 agent steps on the tuning seed, H = 100. The leaderboard's tuning grid
(``npgpe bench --tune``) is then centred on the chosen scale, written into the crawler's
``learner_defaults`` with this file as its source.

A spread σ is reached by the scale s = σ / (the method's generic spread), which multiplies every
length in parameter space and leaves each method's behaviour otherwise
the same (the update is equivariant under w → s·w when these are scaled together):

    ars          noise ν × s, step_size α × s      (Δθ = α/(b σ_R) Σ (r⁺ − r⁻) δ, δ ~ N(0, I))
    pgpe         init_std × s                      (Δμ ∝ ε, Δσ ∝ (ε² − σ²)/σ: both scale with σ)
    cma-es, sep-cma-es, snes, xnes   init_std × s  (invariant to the scale of w but for σ₀)
    fd           perturbation_std × s, step_size × s²   (g_FD ∝ 1/s)

The online learners are not piloted: their crawler defaults come from tools/tune_crawler.py (a 10-point
grid × 12 trials, centred by its own pilot).

    python tools/leaderboard_pilot.py [--trials 4] [--steps 20000] [--spreads 0.5 1.581 5 15.81]
        [--out docs/results/leaderboard_pilot.json] [--sweep-dir runs/leaderboard_pilot]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.experiments import bench, sweep
from npgpe.training import default_hparams
from npgpe.algorithms import learner_class
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]
SPREADS = (0.5, 0.5 * 10 ** 0.5, 5.0, 5 * 10 ** 0.5)
METHODS = ("ars", "pgpe", "cma-es", "sep-cma-es", "snes", "xnes", "fd")
#: hyper-parameter → the power of s it is multiplied by (each method's ``scale_powers``, see above)
SCALED = {name: learner_class(name).scale_powers for name in METHODS}


def generic(method: str) -> dict:
    """The method's defaults before any crawler entry (the learner's own, as on the LQR)."""
    return default_hparams(method)


def spread_key(method: str) -> str:
    """The hyper-parameter that is the std of the first candidates around the initial mean."""
    return next(key for key in ("init_std", "noise", "perturbation_std") if key in SCALED[method])


def scale_for(method: str, spread: float) -> float:
    return spread / generic(method)[spread_key(method)]


def scaled(method: str, s: float) -> dict:
    base = generic(method)
    return {key: float(f"{base[key] * s ** power:.4g}") for key, power in SCALED[method].items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--spreads", type=float, nargs="+", default=list(SPREADS))
    parser.add_argument("--methods", nargs="+", default=list(SCALED))
    parser.add_argument("--processes", type=int, default=2, help="CPUs of the local Ray")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/leaderboard_pilot.json")
    parser.add_argument("--sweep-dir", type=Path, default=ROOT / "runs/leaderboard_pilot")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.methods) - set(SCALED))
    if unknown or min(args.spreads) <= 0 or args.trials < 1 or args.steps < 1:
        parser.error(f"methods from {sorted(SCALED)}, positive scales, trials and steps (got {unknown or args})")

    started = time.perf_counter()
    jobs = [(method, scale_for(method, spread)) for method in args.methods for spread in args.spreads]
    configs = [sweep.make_config(task="crawler", learner=method, steps=args.steps, trials=args.trials,
                                 seed=bench.TUNING_SEED, hparams={**scaled(method, s), "horizon": 100},
                                 greedy_steps=bench.GREEDY_STEPS) for method, s in jobs]
    report = sweep.run_sweep(configs, args.sweep_dir, num_cpus=args.processes,
                       swept_keys=sorted({k for c in configs for k in c.hparams}))
    if report["failed"]:
        raise SystemExit(f"{report['failed']} cells failed; the same command reruns them")
    results: dict[str, list[dict]] = {}
    for (method, s), row in zip(jobs, report["rows"]):
        run = json.loads((args.sweep_dir / row["run_dir"] / "result.json").read_text())
        final = np.asarray(run["final_average_reward_per_trial"], dtype=float)
        greedy = np.asarray(run["greedy_average_reward_per_trial"], dtype=float)
        results.setdefault(method, []).append({
            "scale": s, "spread": scaled(method, s)[spread_key(method)], "hparams": scaled(method, s), "diverged": bool(row["diverged"]),
            "final_average_reward": float(final.mean()), "final_se": float(final.std(ddof=1) / np.sqrt(final.size)),
            "greedy_average_reward": float(greedy.mean()), "per_trial_final": final.tolist()})
    chosen = {}
    for method, points in results.items():
        eligible = [p for p in points if not p["diverged"]] or points
        best = max(eligible, key=lambda p: p["final_average_reward"])
        chosen[method] = {"scale": best["scale"], "spread": best["spread"], "hparams": best["hparams"]}
        print(f"{method:11s} " + "  ".join(f"spread {p['spread']:<6.4g} final {p['final_average_reward']:+.5f} "
                                            f"greedy {p['greedy_average_reward']:+.5f}" for p in points)
              + f"  -> spread {best['spread']:.4g} (s = {best['scale']:.4g})")
    out = {"description": __doc__.split("\n\n")[0], "task": "crawler", "seed": bench.TUNING_SEED,
           "trials": args.trials, "steps": args.steps, "horizon": 100, "spreads": args.spreads,
           "scaled": SCALED, "generic": {m: generic(m) for m in args.methods}, "results": results,
           "chosen": chosen, "rule": "the scale with the highest mean final average reward (diverged ones never)",
           "wall_seconds": time.perf_counter() - started, "machine": platform.machine(),
           "command": "python tools/leaderboard_pilot.py"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, out)
    print(f"wrote {args.out} ({out['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
