"""A fall with the learning switched off: was it the update, or the robot's state under the exploration noise?

For one fall of a ``tools/crawler_falls.py`` measurement (its config.json and summary.json: trial k, the
first window below 0.005 m/step ending at step F, windows of w steps), the trial is run again as copies of
itself: the same generators, so up to step T0 = F − 3w, one window before the reward dropped, every copy
is the trial's own trajectory, bit for bit (checked against the measurement's window rewards). At T0
each copy's θ is set to the trial's θ after one of the steps T0, F − 2w, F − w and F (recorded on a
first run to F) and held there; its exploration noise becomes a stream of its own (copy 0 of each θ
keeps the trial's; the others draw from streams of their own, so two θ's copies never share noise). The
copies then act with a fixed policy, from the robot's state at T0 (still
crawling), for ``--hold`` steps. A copy *stops* when one of its windows after T0 falls below 0.005
m/step. With ``--mix``, for each later step m also the two halves swapped: θ = [w(T0), D(m)] and
[w(m), D(T0)] (w the controller's weights, D the exploration's factor), which tells a gait lost with
the mean controller from one lost with the exploration that shrank. With ``--quiet S``, also each moment's w with the exploration all but off
(D = S·I, e.g. 1e-4; control-based learners): is a capture driven by the exploration noise, or does the
mean controller itself lose the gait? Read per θ:

- θ(T0), the policy that crawled, stops in many noise streams: the fall is an event of the robot's state
  (the gait's basin is small under this noise), which no bound on the updates can prevent;
- θ(T0) keeps crawling but θ(F) stops in every stream: the updates took the policy over the edge.

    python tools/frozen_falls.py docs/results/falls/npg-u-2027-k0.01 --trial 85 [--copies 6]
        [--hold 10000] [--mix] [--quiet 1e-4] --out docs/results/falls/frozen-2027-85.json

Each run of the tool is one fall; it writes its JSON when done (nothing partial).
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

from npgpe.algorithms import DivergedError
from npgpe.algorithms.registry import ran_with
from npgpe.algorithms.control_based import ControlExploration
from npgpe.training import Callback, Chunk, InvalidPhysicsError, Plan, RunConfig, train_steps
from npgpe.training.config import STREAMS
from npgpe.training.rundir import write_json

STOPPED = 0.005  # m per agent step: stood still (crawler_falls' fall definition)
LEAD = 3  # windows between T0 and the end of the fall window


class Record(Callback):
    """The learner's θ after the given numbers of steps (NAC(u) applies an update inside the next act)."""

    def __init__(self, at: list[int]):
        self.at, self.theta = set(at), {}

    def on_step(self, chunk, t, s, u, r) -> None:
        if t + 1 in self.at:
            self.theta[t + 1] = chunk.learner.theta.copy()


class Freeze(Callback):
    """From step ``start`` on, θ is held at ``theta`` (row by row), and copy i's exploration noise is drawn
    from ``noise[i]`` (None: its own stream goes on). θ is put back after each learn(); NAC(u) updates θ
    inside act(), before its draw, so its step size α is set to 0 as well (θ + 0·g̃ = θ), and the floor
    on the exploration (``min_std``, applied there too) lowered to the held θ's smallest std."""

    def __init__(self, start: int, theta: np.ndarray, noise: list):
        self.start, self.frozen, self.noise = start, theta, noise

    def on_step(self, chunk, t, s, u, r) -> None:
        if t + 1 < self.start:
            return
        learner = chunk.learner
        if t + 1 == self.start:
            for i, generator in enumerate(self.noise):
                if generator is not None:
                    learner.rngs[i] = generator
            learner.hparams["alpha"] = 0.0
            smallest = float(np.min(self.frozen[:, learner._diagonal_of_factor()]))
            learner.hparams["min_std"] = min(learner.hparams["min_std"], smallest)
        learner.theta = self.frozen.copy()  # undo the step's update: the policy stays fixed


def copies(plan: Plan, trial: int, n: int) -> Chunk:
    """``n`` copies of ``trial`` of the plan's run, each with the trial's own generators (each call of
    ``plan.generators`` makes fresh ones on the same seeds, so each copy draws the same numbers)."""
    own = [plan.generators([trial]) for _ in range(n)]
    rngs = {name: [g for copy in own for g in copy[name]] for name in STREAMS}
    return Chunk.build(replace(plan, chunks=((trial,) * n,)), rngs=rngs)


def measured_fall(directory: Path, trial: int) -> tuple[RunConfig, int, np.ndarray]:
    """The run, the end step F of ``trial``'s fall window and its measured window rewards."""
    stored = json.loads((directory / "config.json").read_text())
    # the hyper-parameters it ran with, not a task default that came later (the crawler's trust_kl)
    config = RunConfig(**{**stored["run"], "hparams": ran_with(stored["run"]["learner"], stored["hparams"])})
    summary = json.loads((directory / "summary.json").read_text())
    fall = next((f for f in summary["falls"] if f["trial"] == trial), None)
    if fall is None:
        fallen = [f["trial"] for f in summary["falls"]]
        raise ValueError(f"trial {trial} did not fall in {directory} (its falls: {fallen or 'none'})")
    for part in sorted(directory.glob("part-*.npz")):
        with np.load(part) as arrays:
            rows = list(arrays["trials"])
            if trial in rows:
                return config, int(fall["fall_window_end_step"]), arrays["window_reward"][rows.index(trial)]
    raise ValueError(f"{directory} holds no part with trial {trial}")


def held_thetas(recorded: dict[int, np.ndarray], moments: list[int], n: int, mix: bool,
                quiet: float | None = None, diagonal: np.ndarray | None = None) -> list[tuple[str, np.ndarray]]:
    """(label, θ) to hold: θ after each moment, and with ``mix`` the halves of the first moment's θ and each
    later one's swapped (the first ``n`` entries are the controller's weights w); with ``quiet``, each
    moment's w with D = quiet·I (``diagonal``: the positions of D's diagonal in θ)."""
    held = [(f"theta({m})", recorded[m]) for m in moments]
    if mix:
        first = recorded[moments[0]]
        for m in moments[1:]:
            later = recorded[m]
            held.append((f"w({moments[0]}) D({m})", np.concatenate([first[:, :n], later[:, n:]], axis=1)))
            held.append((f"w({m}) D({moments[0]})", np.concatenate([later[:, :n], first[:, n:]], axis=1)))
    if quiet is not None:
        for m in moments:
            value = recorded[m].copy()
            value[:, n:] = 0.0
            value[:, diagonal] = quiet
            held.append((f"w({m}) D={quiet:g}", value))
    return held


def frozen_falls(directory: Path, trial: int, n_copies: int, hold: int, noise_seed: int = 0,
                 mix: bool = False, quiet: float | None = None) -> dict:
    config, end, measured = measured_fall(directory, trial)
    plan = Plan.resolve(replace(config, greedy_steps=0))
    w = plan.config.window
    if hold % w:
        raise ValueError(f"--hold {hold} must be a multiple of the measurement's window of {w} steps")
    start = end - LEAD * w
    if start < w:
        raise ValueError(f"the fall of trial {trial} ends at step {end}: too early for {LEAD} windows before it")
    moments = [start, end - 2 * w, end - w, end]
    first = copies(replace(plan, config=replace(plan.config, steps=end)), trial, 1)
    record = Record(moments)
    train_steps(first, 0, [record])
    if not np.array_equal(first.curve.reward[0, : end // w], measured[: end // w]):
        raise ValueError(f"trial {trial} rerun is not the measured trajectory (the code changed since {directory})")
    diagonal = None
    if quiet is not None:
        if not isinstance(first.learner, ControlExploration):
            raise ValueError(f"--quiet holds D = S·I of a control-based learner, not of {config.learner}")
        diagonal = first.learner._diagonal_of_factor()
    held_list = held_thetas(record.theta, moments, plan.controller.n_params, mix, quiet, diagonal)
    n = len(held_list) * n_copies
    theta = np.concatenate([np.repeat(value, n_copies, axis=0) for _, value in held_list])
    noise = [None if i % n_copies == 0 else
             np.random.Generator(np.random.PCG64(np.random.SeedSequence(noise_seed, spawn_key=(trial, i))))
             for i in range(n)]
    steps = start + hold
    held = copies(replace(plan, config=replace(plan.config, steps=steps)), trial, n)
    started = time.perf_counter()
    train_steps(held, 0, [Freeze(start, theta, noise)])
    reward = held.curve.reward[:, : steps // w]
    same_before = bool(np.array_equal(reward[:, : start // w], np.repeat(measured[None, : start // w], n, axis=0)))
    after = reward[:, start // w:]
    result = {"source": str(directory), "trial": trial, "fall_window_end": end, "window": w, "start": start,
              "hold": hold, "copies_per_theta": n_copies, "noise_seed": noise_seed, "seconds": time.perf_counter() - started,
              "copies_equal_the_measured_run_before_start": same_before,
              "measured_windows_from_start": measured[start // w: start // w + LEAD + 1].tolist(), "thetas": []}
    for j, (label, value) in enumerate(held_list):
        rows = after[j * n_copies:(j + 1) * n_copies]
        stops = [int(np.flatnonzero(row < STOPPED)[0]) if (row < STOPPED).any() else None for row in rows]
        result["thetas"].append({
            "held": label, "stopped": sum(s is not None for s in stops),
            "stopped_in_window": stops, "mean_reward_held": float(np.mean(rows)),
            "window_reward": rows.tolist(), "theta": value[0].tolist(),
            "exploration_std": held.learner.exploration_scale(value)[0].tolist()})
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("measurement", type=Path, help="a crawler_falls directory (config.json, summary.json, parts)")
    parser.add_argument("--trial", type=int, required=True, help="a trial that fell there")
    parser.add_argument("--copies", type=int, default=6, help="noise streams per θ (the first: the trial's own)")
    parser.add_argument("--hold", type=int, default=10000, help="steps with θ held, from T0")
    parser.add_argument("--noise-seed", type=int, default=0)
    parser.add_argument("--mix", action="store_true", help="also hold θ(T0) and each later θ with their w and D swapped")
    parser.add_argument("--quiet", type=float, default=None, metavar="S",
                        help="also hold each moment's w with D = S·I (exploration all but off; control-based learners)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        if args.quiet is not None and not (np.isfinite(args.quiet) and args.quiet > 0):
            raise ValueError(f"--quiet must be a positive number, got {args.quiet}")
        if args.copies < 1 or args.hold < 1 or args.noise_seed < 0:
            raise ValueError(f"--copies and --hold must be positive and --noise-seed ≥ 0, got {args.copies}, "
                             f"{args.hold} and {args.noise_seed}")
        if not args.out.parent.is_dir():
            raise ValueError(f"--out {args.out}: no directory {args.out.parent}")
        result = frozen_falls(args.measurement, args.trial, args.copies, args.hold, args.noise_seed, args.mix,
                              args.quiet)
        write_json(args.out, result)
    except (ValueError, OSError, KeyError, TypeError, DivergedError, InvalidPhysicsError) as error:
        print(f"frozen_falls: error: {error}", file=sys.stderr)
        return 2
    print(f"trial {args.trial}, fall window ending at {result['fall_window_end']}; θ held from step {result['start']} "
          f"for {args.hold} steps, {args.copies} noise streams each (the copies repeat the measured run up to "
          f"there: {result['copies_equal_the_measured_run_before_start']}):")
    for entry in result["thetas"]:
        print(f"  {entry['held']:<22} (stds {', '.join(f'{x:.3g}' for x in entry['exploration_std'])}): "
              f"{entry['stopped']} of {args.copies} stop, "
              f"mean reward held {entry['mean_reward_held']:.4f} m/step, windows of stopping {entry['stopped_in_window']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
