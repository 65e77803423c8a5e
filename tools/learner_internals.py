"""What a crawler learner does inside a run: actor updates, step lengths, saturation, exploration.

The run is the library's (``npgpe.training.train_chunk``, with a ``Callback`` measuring inside
the loop), so the reward curve is the runner's curve for the same seed and hyper-parameters and
the final average reward is the runner's (its last 10 % of the steps; NaN for a run that stopped
early); per window of ``--window`` steps it also records

- updates:   how many steps changed θ (NAC(u) moves θ only when its critic's estimate passes the
             angle test; the GPOMDP learners move it every step),
- step_norm: Σ ‖Δw‖ over the window's steps (the controller-parameter part of θ),
- saturated: the fraction of (step, control) pairs at which the mean controller's sigmoid slope
             u(1 − u) is below 0.02 (|w·s| > 3.9), where ∂ψ/∂w and so the compatible features vanish,
- at_floor:  the fraction of exploration stds at ``min_std`` at the window's end,
- the trial medians of the largest exploration std and of ‖w‖ at the window's end.

    python tools/learner_internals.py --agent nac-u [--set critic_ridge=0.1] [--trials 4]
        [--steps 40000] [--seed 9001] [--window 2000] [--out docs/results/learner_internals.json]

Each run is appended to ``--out`` as one entry (replacing an entry with the same arguments).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe.algorithms import learner_names
from npgpe.cli.common import setting
from npgpe.experiments.stats import mean_se
from npgpe.training import Callback, Plan, RunConfig, train_chunk
from npgpe.training.rundir import write_json

ROOT = Path(__file__).resolve().parents[1]
SATURATED_SLOPE = 0.02  # u(1 − u) below this: the sigmoid is flat (the saturation measure)


class Internals(Callback):
    """The per-window statistics of the module docstring, collected inside the library's loop.

    θ before step t is θ after step t − 1 (or at the start), so a copy kept at the end of each
    ``on_step`` gives Δθ of the next step, including an update NAC(u) makes inside ``act``.
    """

    def __init__(self, trials: int, n_windows: int):
        self.updates, self.step_norm, self.saturated, self.at_floor, self.max_std, self.w_norm = (
            np.zeros((trials, n_windows)) for _ in range(6))
        self.closed = 0  # windows closed so far (the curve holds sums in the open one)

    def on_start(self, chunk, start: int) -> None:
        self.theta = chunk.learner.theta.copy()

    def on_step(self, chunk, t, s, u, r) -> None:
        learner, controller, k = chunk.learner, chunk.plan.controller, t // chunk.plan.config.window
        change = learner.theta - self.theta
        self.updates[:, k] += np.any(change != 0, axis=1)
        self.step_norm[:, k] += np.sqrt(np.sum(change[:, :controller.n_params] ** 2, axis=1))
        mean_control = controller(s, learner.mean_params)
        self.saturated[:, k] += np.mean(mean_control * (1 - mean_control) < SATURATED_SLOPE, axis=1)
        self.theta = learner.theta.copy()

    def on_window(self, chunk, index: int) -> None:
        learner = chunk.learner
        scale = learner.exploration_scale()
        self.at_floor[:, index] = np.mean(scale <= learner.hparams["min_std"], axis=1)
        self.max_std[:, index] = scale.max(axis=1)
        self.w_norm[:, index] = np.linalg.norm(learner.mean_params, axis=1)
        self.closed = index + 1


def internals(agent: str, overrides: dict, trials: int, steps: int, seed: int, window: int) -> dict:
    config = RunConfig(task="crawler", learner=agent, steps=steps, trials=trials, seed=seed, hparams=dict(overrides),
                       workers=1, window=window, greedy_steps=0)
    plan = Plan.resolve(config)
    n_windows = config.n_windows
    seen = Internals(trials, n_windows)
    started = time.perf_counter()
    result = train_chunk(plan, callbacks=[seen])
    stopped = result["stopped"]
    reward = np.array(result["window_reward"], dtype=float)
    reward[:, seen.closed:] /= window  # a run stopped early: the open window's sum over the window's length
    saturated = seen.saturated / window
    short_window = min(n_windows, 20000 // window) - 1
    final, at_20k = result["final_average_reward"], reward[:, short_window]  # NaN final for a stopped run
    per_window = {
        "step": [(k + 1) * window for k in range(n_windows)],
        "reward": reward.mean(axis=0).tolist(), "updates": seen.updates.mean(axis=0).tolist(),
        "step_norm_median": np.median(seen.step_norm, axis=0).tolist(), "saturated": saturated.mean(axis=0).tolist(),
        "at_floor": seen.at_floor.mean(axis=0).tolist(), "max_std_median": np.median(seen.max_std, axis=0).tolist(),
        "w_norm_median": np.median(seen.w_norm, axis=0).tolist(),
    }
    entry = {"agent": agent, "overrides": overrides, "trials": trials, "steps": steps, "seed": seed, "window": window,
             "diverged": stopped.get("reason") if stopped.get("diverged") else None,
             "final_average_reward": _mean_and_se(final), "reward_at_20k_window": _mean_and_se(at_20k),
             "final_minus_20k": _mean_and_se(final - at_20k), "trials_losing": int(np.sum(final < at_20k)),
             "per_window": per_window, "wall_seconds": time.perf_counter() - started}
    if "invalid_physics" in stopped:
        entry["invalid_physics"] = stopped["invalid_physics"]
    return entry


def _mean_and_se(x) -> dict:
    """mean ± s.e. over trials (``npgpe.experiments.stats.mean_se``), as {"mean", "se"}."""
    summary = mean_se(x)
    return {"mean": summary["mean"], "se": summary["se"]}


def summary(entry: dict, at_steps=(2000, 6000, 10000, 20000, 30000, 40000, 60000, 80000, 100000)) -> str:
    pw = entry["per_window"]
    lines = [f"{entry['agent']} {entry['overrides'] or 'defaults'} seed {entry['seed']}, {entry['trials']} trials: "
             f"at 20k {entry['reward_at_20k_window']['mean']:.4f}, final {entry['final_average_reward']['mean']:.4f}, "
             f"final − 20k {entry['final_minus_20k']['mean']:+.4f} ± {entry['final_minus_20k']['se']:.4f}, "
             f"{entry['trials_losing']}/{entry['trials']} trials losing",
             "| step | reward | updates / window | Σ‖Δw‖ / window | saturated | at min_std | max std | ‖w‖ |",
             "|---|---|---|---|---|---|---|---|"]
    for k, step in enumerate(pw["step"]):
        if step in at_steps:
            lines.append(f"| {step} | {pw['reward'][k]:.4f} | {pw['updates'][k]:.1f} | {pw['step_norm_median'][k]:.3g} "
                         f"| {pw['saturated'][k]:.2f} | {pw['at_floor'][k]:.2f} | {pw['max_std_median'][k]:.3g} "
                         f"| {pw['w_norm_median'][k]:.3g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learner", "--agent", dest="agent", required=True, choices=learner_names())
    parser.add_argument("--set", action="append", default=[], help="KEY=VALUE, a learner hyper-parameter")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=40000)
    parser.add_argument("--seed", type=int, default=9001)
    parser.add_argument("--window", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/learner_internals.json")
    args = parser.parse_args(argv)
    try:
        overrides = dict(setting(item) for item in args.set)  # the CLI's KEY=VALUE parsing
    except argparse.ArgumentTypeError as error:
        print(f"learner_internals: error: --set: {error}", file=sys.stderr)
        return 2
    if args.trials < 2 or args.window < 1 or args.steps < args.window or args.steps % args.window:
        print("learner_internals: error: need --trials ≥ 2 and --steps a positive multiple of --window",
              file=sys.stderr)
        return 2
    try:
        Plan.resolve(RunConfig(task="crawler", learner=args.agent, steps=args.steps, trials=args.trials,
                               seed=args.seed, hparams=overrides, window=args.window))  # bad values raise here
        report = json.loads(args.out.read_text()) if args.out.exists() else {"runs": []}
    except (ValueError, UnicodeDecodeError) as error:
        print(f"learner_internals: error: {error}", file=sys.stderr)
        return 2
    entry = internals(args.agent, overrides, args.trials, args.steps, args.seed, args.window)
    key = lambda e: (e["agent"], json.dumps(e["overrides"], sort_keys=True), e["trials"], e["steps"], e["seed"], e["window"])
    report["runs"] = [e for e in report["runs"] if key(e) != key(entry)] + [entry]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, report)
    print(summary(entry))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
