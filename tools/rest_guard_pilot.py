"""A pilot of a rest-point guard for the crawler's control-based learners (beyond the paper, not an option yet).

docs/FALLS.md ("Rest points") finds that the captures and the greedy controllers that do not start from rest
mostly share a stable rest point of the mean controller u = σ(A q + b): targets u* = ψ(T(u*)) with
ρ(diag(u*(1 − u*)) A T'(u*)) < 1, T the measured servo map. This pilot keeps the learner's w away from
them: every ``--window`` steps, for each trial whose w has a rest point with ρ < ``--rho``, the smallest
change of one bias b_i (of STEPS, either control, either sign) after which every rest point has ρ ≥ ρ_min
is added to w (and to the trust region's anchor θ_a, so the bound does not pull it back). Where no such
change of at most 10 exists, w is left as it is and the window is counted as unguarded.

    python tools/rest_guard_pilot.py --learner npg-u --trials 100 --steps 20000 --seed 2027 --only 2 \
        [--rho 1.5] [--window 1000] [--set KEY=VALUE] [--off] --out F.json

``--moves all`` lets a move change any one of the six weights. ``--off`` runs the same trials without the guard (the same callbacks' measurements, nothing moved).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rest_points as rp  # noqa: E402
from crawler_falls import falls  # noqa: E402
from npgpe.algorithms import learner_names  # noqa: E402
from npgpe.cli.common import setting  # noqa: E402
from npgpe.training import Callback, Plan, RunConfig, train_chunk  # noqa: E402
from tasks.crawler import CONTROL_PERIOD  # noqa: E402

#: The changes of one weight tried, smallest first (each on every allowed weight, either sign).
STEPS = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)
GRID = 201  # the lattice of rest_points_measured's search: about 8 ms per w, a quarter of the points of 401


def min_rho(w: np.ndarray, table: np.ndarray) -> float:
    points = rp.rest_points_measured(w, table, grid=GRID)
    return min((p["rho"] for p in points), default=np.inf)


def guard_move(w: np.ndarray, table: np.ndarray, rho_min: float, indices=(2, 5),
               now: float | None = None) -> tuple[np.ndarray | None, float]:
    """(Δw, the smallest ρ after it): the smallest change of one weight of ``indices`` (default b₁ and b₂
    in w's layout, row by row: A_i1, A_i2, b_i) after which no rest point has ρ < ρ_min; (zeros, ρ) if
    none is needed, (None, ρ) if none of STEPS works. ``now``: w's smallest ρ, where the caller has it."""
    now = min_rho(w, table) if now is None else now
    if now >= rho_min:
        return np.zeros_like(w), now
    for step in STEPS:
        for index in indices:
            for sign in (-1.0, 1.0):
                delta = np.zeros_like(w)
                delta[index] = sign * step
                after = min_rho(w + delta, table)
                if after >= rho_min:
                    return delta, after
    return None, now


class RestGuard(Callback):
    def __init__(self, table, rho_min: float, trials: int, n_windows: int, active: bool, indices=(2, 5)):
        self.table, self.rho_min, self.active, self.indices = table, rho_min, active, indices
        self.rho = np.full((trials, n_windows), np.nan)  # the smallest ρ of w at each window's end, before the move
        self.moved = np.zeros((trials, n_windows))  # |Δw| added there
        self.unguarded = np.zeros((trials, n_windows), dtype=bool)
        self.moves: list[list[dict]] = [[] for _ in range(trials)]  # each move: window, weight index, change

    def on_window(self, chunk, index: int) -> None:
        n = chunk.plan.controller.n_params
        learner = chunk.learner
        for k in range(learner.theta.shape[0]):
            w = learner.theta[k, :n].copy()
            if not np.all(np.isfinite(w)):
                continue
            self.rho[k, index] = min_rho(w, self.table)
            delta, _ = (guard_move(w, self.table, self.rho_min, self.indices, now=self.rho[k, index])
                        if self.active else (None, None))
            if delta is None:
                self.unguarded[k, index] = self.active and self.rho[k, index] < self.rho_min
                continue
            learner.theta[k, :n] += delta
            if getattr(learner, "_bounded", False):
                learner.anchor[k, :n] += delta
            self.moved[k, index] = float(np.abs(delta).sum())
            if delta.any():
                i = int(np.flatnonzero(delta)[0])
                self.moves[k].append({"window": index, "weight": i, "change": float(delta[i]),
                                      "rho_before": round(float(self.rho[k, index]), 4)})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learner", choices=learner_names(), default="npg-u")
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=30000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--window", type=int, default=1000)
    parser.add_argument("--only", type=int, nargs="+")
    parser.add_argument("--rho", type=float, default=1.5)
    parser.add_argument("--off", action="store_true")
    parser.add_argument("--moves", choices=("bias", "all"), default="bias",
                        help="the weights a move may change: the two biases, or any of the six")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    config = RunConfig(task="crawler", learner=args.learner, steps=args.steps, trials=args.trials, seed=args.seed,
                       hparams=dict(setting(s) for s in args.set), window=args.window, workers=1)
    chosen = tuple(sorted(set(args.only))) if args.only else tuple(range(args.trials))
    plan = replace(Plan.resolve(config), chunks=(chosen,))
    started = time.perf_counter()
    table = rp.servo_map("crawler")
    guard = RestGuard(table, args.rho, len(chosen), config.n_windows, active=not args.off,
                      indices=(2, 5) if args.moves == "bias" else tuple(range(6)))
    result = train_chunk(plan, callbacks=[guard])
    reward = np.asarray(result["window_reward"], dtype=float)
    greedy = np.asarray(result["greedy_average_reward"], dtype=float)
    final_w = np.asarray(result["final_mean_params"], dtype=float)
    fell = {f["row"]: f for f in falls(reward)}
    rows = []
    for k, trial in enumerate(chosen):
        row = {"trial": trial, "final": float(result["final_average_reward"][k]), "greedy_m_per_step": float(greedy[k]),
               "fell_at": (fell[k]["window"] + 1) * args.window if k in fell else None,
               "windows_moved": int((guard.moved[k] > 0).sum()), "bias_moved_total": float(guard.moved[k].sum()),
               "windows_unguarded": int(guard.unguarded[k].sum()), "moves": guard.moves[k],
               "rho_by_window": [None if not np.isfinite(x) else round(float(x), 3) for x in guard.rho[k]],
               "window_reward": [round(float(x), 5) for x in reward[k]], "final_min_rho": min_rho(final_w[k], table)}
        rows.append(row)
        print(f"trial {trial}: final {row['final']:.4f}, greedy {row['greedy_m_per_step']:.4f} m/step, "
              f"fell at {row['fell_at']}, moved in {row['windows_moved']} windows (Σ|Δw| {row['bias_moved_total']:.2f}), "
              f"unguarded {row['windows_unguarded']}", flush=True)
    finals = np.array([r["final"] for r in rows])
    greedy_ms = greedy / CONTROL_PERIOD  # the crawler's default 0.2 s: m/step to m/s
    summary = {"trials": len(rows), "falls": len(fell), "final_mean": float(finals.mean()),
               "final_se": float(finals.std(ddof=1) / np.sqrt(len(finals))) if len(finals) > 1 else None,
               "greedy_mean_m_per_step": float(greedy.mean()),
               "greedy_below_0.15_m_per_s": int((greedy_ms < 0.15).sum()),
               "windows_moved": int((guard.moved > 0).sum()), "windows_unguarded": int(guard.unguarded.sum())}
    print(json.dumps(summary), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "command": "python tools/rest_guard_pilot.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "guard": not args.off, "moves": args.moves, "rho_min": args.rho, "config": {"learner": args.learner, "seed": args.seed,
        "trials": args.trials, "steps": args.steps, "window": args.window, "hparams": config.hparams},
        "seconds": time.perf_counter() - started, "summary": summary, "trials": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
