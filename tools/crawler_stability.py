"""Crawler model checks: stability under uniformly random actions, gait speed, physics cost.

    python tools/crawler_stability.py stability --steps 1000000 --seed 0
    python tools/crawler_stability.py timing --runs 7
    python tools/crawler_stability.py gait --cycles 20

stability: steps the default model (or --model FILE) with uniformly random
actions in [0, 1]^n, N_SUBSTEPS physics steps per agent step, and reports
MuJoCo warnings, NaNs, the largest |pitch|, the torso height range and the
first step at which the task's ``invalid_state`` trips (the check training
stops on). Exit status 1 if any warning, NaN or invalid state occurred.

timing: median over --runs runs of the mj_step time per agent step (µs),
random actions, the timing covering only mj_step.

gait: the scripted open-loop gait (servo targets cycling through the corners
(0,0) -> (1,0) -> (1,1) -> (0,1)): metres per cycle and m/s, forward and reversed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import mujoco
import numpy as np

from tasks import crawler

GAIT = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]


def stability(model, steps: int, seed: int, report_every: int = 0) -> dict:
    data = mujoco.MjData(model)
    crawler.reset_data(model, data)
    n_sub = crawler.n_substeps(model)
    rng = np.random.default_rng(seed)
    chunk = 10_000
    max_pitch, z_min, z_max = 0.0, np.inf, -np.inf
    nan_step = invalid = None
    qpos, warning_counts = data.qpos[None], data.warning.number[None]  # views, read after every step
    start = time.perf_counter()
    done = 0
    while done < steps:
        k = min(chunk, steps - done)
        ctrl = crawler.action_to_ctrl(model, rng.random((k, model.nu)))
        for i in range(k):
            data.ctrl[:] = ctrl[i]
            mujoco.mj_step(model, data, n_sub)
            pitch = abs(data.qpos[2])
            if pitch > max_pitch:
                max_pitch = pitch
            z = data.qpos[1]
            z_min = min(z_min, z)
            z_max = max(z_max, z)
            if nan_step is None and not (np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))):
                nan_step = done + i
            if invalid is None:
                reason = crawler.invalid_state(qpos, warning_counts)[0]
                invalid = None if reason is None else {"step": done + i + 1, "reason": reason}
        done += k
        if report_every and done % report_every == 0:
            print(f"{done} steps, {time.perf_counter() - start:.0f} s, max |pitch| {np.degrees(max_pitch):.2f} deg, "
                  f"warnings {int(data.warning.number.sum())}", flush=True)
    warnings = {mujoco.mjtWarning(i).name: int(data.warning[i].number)
                for i in range(len(data.warning)) if data.warning[i].number}
    return {"agent_steps": steps, "seed": seed, "warnings": warnings, "first_nan_step": nan_step,
            "first_invalid_state": invalid,
            "max_abs_pitch_deg": float(np.degrees(max_pitch)), "torso_z_min_m": float(z_min),
            "torso_z_max_m": float(z_max), "final_x_m": float(data.qpos[0]),
            "wall_s": time.perf_counter() - start}


def timing(model, runs: int, steps: int, seed: int) -> dict:
    data = mujoco.MjData(model)
    n_sub = crawler.n_substeps(model)
    rng = np.random.default_rng(seed)
    per_run = []
    for _ in range(runs):
        crawler.reset_data(model, data)
        ctrl = crawler.action_to_ctrl(model, rng.random((steps, model.nu)))
        total = 0.0
        for i in range(steps):
            data.ctrl[:] = ctrl[i]
            t = time.perf_counter()
            mujoco.mj_step(model, data, n_sub)
            total += time.perf_counter() - t
        per_run.append(total / steps * 1e6)
    return {"runs_us_per_agent_step": [round(v, 1) for v in per_run],
            "median_us_per_agent_step": float(np.median(per_run)), "n_substeps": n_sub,
            "median_us_per_mj_step": float(np.median(per_run)) / n_sub}


def gait(model, cycles: int) -> dict:
    data = mujoco.MjData(model)
    out = {}
    for name, seq in (("forward", GAIT), ("reversed", GAIT[::-1])):
        crawler.reset_data(model, data)
        xs = [data.qpos[0]]
        for _ in range(cycles):
            for u in seq:
                crawler.agent_step(model, data, u)
            xs.append(data.qpos[0])
        per_cycle = np.diff(xs)
        steady = per_cycle[1:]
        period = len(seq) * crawler.CONTROL_PERIOD
        out[name] = {"first_cycle_m": float(per_cycle[0]), "m_per_cycle": float(steady.mean()),
                     "m_per_cycle_std": float(steady.std()), "speed_m_per_s": float(steady.mean() / period)}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("check", choices=["stability", "timing", "gait"])
    parser.add_argument("--model", default=None, help="crawler MJCF file (default: crawler_mjcf/crawler.xml)")
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--cycles", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    model = crawler.load_model(args.model)
    if args.check == "stability":
        result = stability(model, args.steps, args.seed, report_every=100_000)
    elif args.check == "timing":
        result = timing(model, args.runs, min(args.steps, 2000), args.seed)
    else:
        result = gait(model, args.cycles)
    print(json.dumps(result, indent=2))
    if args.check == "stability" and (result["warnings"] or result["first_nan_step"] is not None
                                      or result["first_invalid_state"] is not None):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
