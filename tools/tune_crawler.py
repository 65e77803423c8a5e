"""Fair hyper-parameter sweep of the crawler learners (section 4.3), one command.

Every method gets the same budget: the same number of grid points (5 step sizes α × 2 initial
exploration stds σ₀), the same tuning trials and steps per point, the same tuning seed. The choice
is the grid point with the highest mean final average reward (the runner's mean reward over the
last 10 % of steps) on the tuning seed; diverged points are never chosen. The choice is then
re-run on a different seed (held-out evaluation), reported next to the tuning number.

Grids. α: five values at half-decade spacing spanning two decades, c × {0.1, 0.316, 1, 3.16, 10},
centred per method from a short pilot (4 trials × 4000 steps, seed 1000) because the methods'
step-size scales differ by orders of magnitude: NAC(u) moves θ once per critic convergence check
(every ≥ 20 steps) rather than every step, and did not learn at all at the placeholder default
×{0.1, 1, 10} (α ≤ 0.5) in the pilot, while NPG(w) saturated the sigmoids (reward ≈ 0) at α ≥ 3.
σ₀ (initial C = σ₀I for parameter-based, D = σ₀I for control-based exploration): the placeholder
default and half of it, for every method alike.

    python tools/tune_crawler.py [--trials 12] [--steps 20000] [--seed 1000] [--eval-seed 2000]
        [--processes 2] [--address auto|HOST:PORT] [--methods npg-w npg-u nac-u]
        [--out docs/results/tuning_crawler.json] [--sweep-dir runs/tune_crawler]

Each grid point is one cell of ``npgpe.sweep`` (a Ray task, workers=1 inside): on a local Ray with
--processes CPUs, or on the cluster at --address. The cells' run directories and tables go to
--sweep-dir (tuning/ and evaluation/), so a run stopped part way reruns only the missing cells.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.experiments import sweep
from npgpe.training import current_keys, default_hparams
from npgpe.experiments.stats import mean_se
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]
ALPHA_FACTORS = (0.1, 10 ** -0.5, 1.0, 10 ** 0.5, 10.0)
# grid centres from the pilot (see the module docstring)
ALPHA_CENTRES = {"npg-w": 10 ** -0.5, "npg-u": 10 ** -0.5, "nac-u": 5.0,
                 "vpg-w": 1e-3, "vpg-u": 1e-3}
STD_FACTORS = (0.5, 1.0)
# the placeholder defaults the sweep replaced (the crawler entries of learners._TASK_DEFAULTS)
PLACEHOLDER_STD = {"npg-w": 1.0, "vpg-w": 1.0, "npg-u": 0.2, "vpg-u": 0.2, "nac-u": 0.2}


def grid(method: str) -> list[dict]:
    centre = ALPHA_CENTRES[method]
    return [{"alpha": float(f"{centre * f:.4g}"), "init_std": float(PLACEHOLDER_STD[method] * s)}
            for s in STD_FACTORS for f in ALPHA_FACTORS]


CONTROL_PERIOD = 0.2  # s per agent step of the crawler (tasks/crawler.py): greedy reward per step -> m/s


def cells(jobs) -> list:
    return [sweep.make_config(task="crawler", learner=method, steps=steps, trials=trials, seed=seed,
                              hparams=dict(hparams), greedy_steps=greedy_steps)
            for method, hparams, trials, steps, seed, greedy_steps in jobs]


def summary(run_dir: Path, hparams: dict) -> dict:
    """A finished cell as the tool reports it: per-trial numbers from its run directory."""
    result = current_keys(json.loads((run_dir / "result.json").read_text()))
    with np.load(run_dir / "curves.npz") as curves:
        window_reward, greedy = curves["window_reward"], curves["greedy_average_reward"]
    out = {
        "method": result["learner"], "hparams": hparams, "seed": result["seed"], "trials": result["trials"],
        "steps": result["steps"], "diverged": bool(result["diverged"]),
        "final_average_reward": mean_se(result["final_average_reward_per_trial"]),
        "run_average_reward": mean_se(window_reward.mean(axis=1)),
        "per_trial_final": [float(v) for v in result["final_average_reward_per_trial"]],
        "wall_seconds": float(result["wall_seconds"]),
    }
    if result["greedy_steps"]:
        out["greedy_speed_m_per_s"] = mean_se(greedy / CONTROL_PERIOD)
    return out


def run_cells(jobs, sweep_dir: Path, on_result) -> list[dict]:
    """The jobs as one sweep in ``sweep_dir``; ``on_result(summary)`` for each, cells done before first, the
    others as they finish. A cell that failed (its worker died past the retries) stops the tool."""
    hparams_of = {sweep.cell_id(c)[:12]: hp for c, (_, hp, *_) in zip(cells(jobs), jobs)}
    done_before = []

    def arrived(row):
        if row["status"] == "done":
            on_result(summary(sweep_dir / row["run_dir"], hparams_of[row["cell"]]))

    report = sweep.run_sweep(cells(jobs), sweep_dir, swept_keys=["alpha", "init_std"], on_cell=arrived)
    ran = {c[:12] for c in report["ran"]}
    for row in report["rows"]:
        if row["cell"] not in ran:
            done_before.append(summary(sweep_dir / row["run_dir"], hparams_of[row["cell"]]))
    for res in done_before:
        on_result(res)
    failed = [f"{r['agent']} {r['hparams']}: {r['reason']}" for r in report["rows"] if r["status"] == "failed"]
    if failed:
        raise SystemExit(f"{len(failed)} cells failed ({'; '.join(failed)}); the same command reruns them")
    return [summary(sweep_dir / r["run_dir"], hparams_of[r["cell"]]) for r in report["rows"]]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=12)
    parser.add_argument("--steps", type=int, default=20000, help="the horizon of Fig. 4: tune on the budget you report")
    parser.add_argument("--seed", type=int, default=1000, help="tuning seed")
    parser.add_argument("--eval-seed", type=int, default=2000, help="held-out seed for the chosen point")
    parser.add_argument("--processes", type=int, default=2, help="CPUs of the local Ray")
    parser.add_argument("--address", help="run the cells on this Ray cluster (auto or HOST:PORT) instead")
    parser.add_argument("--methods", nargs="+", default=["npg-w", "npg-u", "nac-u"])
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/tuning_crawler.json")
    parser.add_argument("--sweep-dir", type=Path, default=ROOT / "runs/tune_crawler",
                        help="the cells' run directories and tables (tuning/, evaluation/)")
    args = parser.parse_args(argv)

    started = time.perf_counter()
    jobs = [(m, hp, args.trials, args.steps, args.seed, 0) for m in args.methods for hp in grid(m)]
    report = {
        "description": "crawler sweep: same budget per method; choice = best mean final average "
                       "reward (m per 0.2 s step, last 10% of steps) on the tuning seed, then "
                       "evaluated on the held-out seed",
        "command": "python tools/tune_crawler.py " + " ".join(
            f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
            for k, v in vars(args).items() if k not in ("out", "sweep_dir", "address") and v is not None),
        "budget_per_method": {"grid_points": len(ALPHA_FACTORS) * len(STD_FACTORS), "trials": args.trials,
                              "steps": args.steps, "tuning_seed": args.seed, "eval_seed": args.eval_seed},
        "grid": {m: {"alpha": sorted({p["alpha"] for p in grid(m)}),
                     "init_std": sorted({p["init_std"] for p in grid(m)})} for m in args.methods},
        "pilot": "4 trials x 4000 steps, seed 1000, default init_std: final average reward (m/step) "
                 "npg-w alpha 0.01 -0.0024, 0.1 0.0012, 1 0.0197, 3 -0.00004, 10 -0.00001; "
                 "npg-u 0.01 -0.0005, 0.1 0.0223, 1 0.0158; nac-u 0.005 -0.0024, 0.05 -0.0023, "
                 "0.5 -0.0015, 5 0.0128, 50 0.0079",
        "fixed": {m: {k: v for k, v in default_hparams(m).items() if k not in ("alpha", "init_std")}
                  for m in args.methods},
        "results": [], "choice": {}, "evaluation": {},
        "machine": platform.processor() or platform.machine(),
    }

    def write():
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.out, report)

    def tuned(res):
        report["results"].append(res)
        f = res["final_average_reward"]
        print(f"{res['method']:6s} alpha={res['hparams']['alpha']:<8g} std={res['hparams']['init_std']:<5g} "
              f"final={f['mean']:+.5f}±{f['se']:.5f} diverged={res['diverged']} "
              f"({res['wall_seconds']:.0f}s)", flush=True)
        write()

    def evaluated(res):
        report["evaluation"][res["method"]] = res
        print(f"eval {res['method']:6s} {res['hparams']} final={res['final_average_reward']['mean']:+.5f}"
              f"±{res['final_average_reward']['se']:.5f} greedy={res['greedy_speed_m_per_s']['mean']:.4f} m/s",
              flush=True)

    owned = sweep.connect(args.address, args.processes)  # one Ray for both sweeps
    try:
        run_cells(jobs, args.sweep_dir / "tuning", tuned)
        report["sweep_wall_seconds"] = time.perf_counter() - started
        for m in args.methods:
            rows = [r for r in report["results"] if r["method"] == m and not r["diverged"]]
            best = max(rows, key=lambda r: r["final_average_reward"]["mean"])
            report["choice"][m] = {"hparams": best["hparams"], "tuning_final_average_reward": best["final_average_reward"]}
        eval_jobs = [(m, report["choice"][m]["hparams"], args.trials, args.steps, args.eval_seed, 500)
                     for m in args.methods]
        for res in run_cells(eval_jobs, args.sweep_dir / "evaluation", lambda res: None):
            evaluated(res)
    finally:
        if owned:
            import ray

            ray.shutdown()
    report["results"].sort(key=lambda r: (args.methods.index(r["method"]), r["hparams"]["init_std"], r["hparams"]["alpha"]))
    report["total_wall_seconds"] = time.perf_counter() - started
    write()
    print(f"total wall {report['total_wall_seconds']:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
