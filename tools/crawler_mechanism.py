"""Why NPG(w) trails NPG(u) on the crawler: three experiments, each able to refute one hypothesis.

    noise       Does noise pay? At fixed controller mean w, the average reward per step η of the
                exploring policy against the exploration scale: parameter noise w̃ ~ N(w, σ²I) drawn
                afresh every step (what NPG(w) executes) and control noise u ~ N(ψ(s, w), σ_u²I)
                (what NPG(u) executes). If η grew with σ at NPG(w)'s learned w, a growing C would be
                correct ascent of η(θ) and the trouble would lie in the landscape, not the estimator.
    saturation  The fraction of steps whose sigmoid slope u_i(1 − u_i) is below 0.02 along the run,
                for the executed controller parameters (w̃ for npg-w, w for npg-u and nac-u).
    snr         Estimator quality: with θ frozen, the per-window GPOMDP estimate
                G = Σ_{t in window} (r_t − b_{t−1}) z̃_t of each learner, restricted to w; its
                signal-to-noise ratio and the angle between the two methods' mean directions.

Learned controllers come from runs of ``npgpe train`` (``final_mean_params`` of result.json);
the CMA-ES optimum from docs/results/crawler_optimum.json. Every subcommand writes
docs/results/mechanism_<name>.json and prints its table.

    python tools/crawler_mechanism.py noise --npg-w-run DIR --npg-u-run DIR
    python tools/crawler_mechanism.py saturation [--trials 16] [--steps 20000] [--seed 7000]
    python tools/crawler_mechanism.py snr --npg-u-run DIR
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import tasks
from npgpe.cli.common import Parser, UsageError
from npgpe.algorithms import is_parameter_based
from npgpe.experiments.stats import mean_se, standard_error
from npgpe.training import (Callback, Plan, Policy, RunConfig, controller_for, current_keys, default_hparams,
                            learner_for, train_chunk)
from npgpe.training.rundir import write_json

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
OPTIMUM = RESULTS / "crawler_optimum.json"
SLOPE_THRESHOLD = 0.02  # u(1 − u) below this: |Σ_j s_j w_ij| > 3.87, the sigmoid is flat (issue 8)
STUCK = 0.005  # m per step, as in tools/crawler_npgw_study.py


# ----------------------------------------------------------------------------- inputs

def learned_params(run_dir: Path, agent: str) -> dict:
    """final_mean_params and per-trial numbers of an ``npgpe train`` run of ``agent`` on the crawler."""
    path = Path(run_dir) / "result.json"
    if not path.is_file():
        raise UsageError(f"{run_dir}: not a finished run directory (no result.json)")
    try:
        result = config = current_keys(json.loads(path.read_text()))
    except json.JSONDecodeError as error:
        raise UsageError(f"{path}: not JSON ({error.msg})") from None
    if config.get("task") != "crawler" or config.get("learner") not in (agent, "npgpe" if agent == "npg-w" else agent):
        raise UsageError(f"{run_dir}: a run of {config.get('learner')!r} on {config.get('task')!r}, "
                         f"expected {agent!r} on 'crawler'")
    if result.get("diverged"):
        raise UsageError(f"{run_dir}: the run diverged")
    return {"run": str(run_dir), "seed": config["seed"], "steps": config["steps"], "trials": config["trials"],
            "hparams": result["hparams"], "w": np.asarray(result["final_mean_params"], dtype=float),
            "final_average_reward": np.asarray(result["final_average_reward_per_trial"], dtype=float),
            "greedy_average_reward": np.asarray(result["greedy_average_reward_per_trial"], dtype=float)}


def optimum_params() -> np.ndarray:
    return np.asarray(json.loads(OPTIMUM.read_text())["best_params"], dtype=float)


def _write(name: str, payload: dict, out: Path | None) -> Path:
    path = out or RESULTS / f"mechanism_{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, payload)
    return path


# ----------------------------------------------------------------------------- a. does noise pay?

def exploring_average_reward(w: np.ndarray, parameter_std: np.ndarray, control_std: np.ndarray, steps: int,
                             transient: int, rngs: list[np.random.Generator]) -> np.ndarray:
    """η per row k: mean reward per step over steps [transient, steps) from the task's initial state.

    Row k executes u = ψ(s, w̃ + σ_u,k ε), w̃ = w_k + σ_k ⊙ ξ with ξ ~ N(0, I_n), ε ~ N(0, I_m) drawn
    afresh every step; σ_k = ``parameter_std[k]`` (n,) is parameter noise (NPG(w)'s w̃ ~ N(w, C)
    for C diagonal), σ_u,k = ``control_std[k]`` control noise (NPG(u)'s u ~ N(ψ(s, w), σ_u²I),
    clipped to [0, 1] by the task). All zero: the deterministic controller ψ(s, w_k).
    """
    controller = controller_for("crawler")
    trials = tasks.make_trials("crawler", rngs)
    parameter = np.flatnonzero((parameter_std > 0).any(axis=1))
    control = np.flatnonzero(control_std > 0)
    total = np.zeros(len(rngs))
    for t in range(steps):
        s = controller.state_from_observation(trials.observe())
        w_tilde = w.copy()
        for k in parameter:
            w_tilde[k] = w[k] + parameter_std[k] * rngs[k].standard_normal(w.shape[1])
        u = controller(s, w_tilde)
        for k in control:
            u[k] = u[k] + control_std[k] * rngs[k].standard_normal(u.shape[1])
        r = trials.step(u)
        if t >= transient:
            total += r
    return total / (steps - transient)


def _final_std(run_dir: Path, n_points: int) -> np.ndarray:
    """√diag of the run's exploration covariance at its last curve point, (points, n)."""
    with np.load(Path(run_dir) / "curves.npz") as curves:
        return curves["scale_path"][:n_points, -1]


def noise(args) -> dict:
    n = controller_for("crawler").n_params
    sets = {}
    if args.npg_w_run:
        npg_w = learned_params(args.npg_w_run, "npg-w")
        w = npg_w["w"][:args.points]
        sets["NPG(w)'s learned w"] = {"w": w, "source": npg_w, "replicas": args.replicas,
                                      "own_std": _final_std(args.npg_w_run, len(w))}
    if args.npg_u_run:
        npg_u = learned_params(args.npg_u_run, "npg-u")
        sets["NPG(u)'s learned w"] = {"w": npg_u["w"][:args.points], "source": npg_u, "replicas": args.replicas}
    if not args.no_optimum:
        sets["CMA-ES optimum"] = {"w": optimum_params()[None], "source": None, "replicas": args.optimum_replicas}
    if not sets:
        raise UsageError("noise: nothing to evaluate (give --npg-w-run and/or --npg-u-run, or keep the optimum)")
    levels = [("parameter", s) for s in args.parameter_stds] + [("control", s) for s in args.control_stds if s > 0]

    # one row per (set, point, noise kind, scale, replica); no noise is deterministic: one replica
    rows, parameter_std, control_std = [], [], []
    for set_name, entry in sets.items():
        own = [("parameter, own final std", None)] if "own_std" in entry else []
        for p, w in enumerate(entry["w"]):
            for kind, scale in levels + own:
                std = entry["own_std"][p] if scale is None else np.full(n, scale if kind == "parameter" else 0.0)
                for replica in range(1 if scale == 0 else entry["replicas"]):
                    rows.append((set_name, p, kind, scale, replica, w))
                    parameter_std.append(std)
                    control_std.append(scale if kind == "control" else 0.0)
    children = np.random.SeedSequence(args.seed).spawn(len(rows))
    rngs = [np.random.Generator(np.random.PCG64(c)) for c in children]
    started = time.perf_counter()
    eta = exploring_average_reward(np.stack([r[5] for r in rows]), np.stack(parameter_std), np.array(control_std),
                                   args.steps, args.transient, rngs)
    wall = time.perf_counter() - started

    table = []
    for set_name, entry in sets.items():
        n_points = len(entry["w"])
        own = [("parameter, own final std", None)] if "own_std" in entry else []
        for kind, scale in levels + own:
            per_point, per_point_se, greedy = [], [], []
            for p in range(n_points):
                mine = [i for i, r in enumerate(rows) if r[:4] == (set_name, p, kind, scale)]
                zero = [i for i, r in enumerate(rows) if r[:4] == (set_name, p, "parameter", 0)]
                per_point.append(float(eta[mine].mean()))
                per_point_se.append(mean_se(eta[mine])["se"] if len(mine) > 1 else 0.0)
                greedy.append(float(eta[zero[0]]) if zero else float("nan"))
            per_point, greedy = np.array(per_point), np.array(greedy)
            if n_points > 1:  # s.e. over the points (their spread includes the replicas' noise)
                mean, se = (mean_se(per_point)[key] for key in ("mean", "se"))
                gain, gain_se = (mean_se(per_point - greedy)[key] for key in ("mean", "se"))
            else:  # one point: s.e. over its replicas
                mean, se = per_point[0], per_point_se[0]
                gain, gain_se = per_point[0] - greedy[0], per_point_se[0]
            row = {"set": set_name, "noise": kind, "std": scale, "points": n_points,
                   "replicas": 1 if scale == 0 else entry["replicas"],
                   "eta_mean": float(mean), "eta_se": float(se),
                   "gain_over_deterministic_mean": float(gain), "gain_over_deterministic_se": float(gain_se),
                   "points_with_gain": int((per_point > greedy).sum()) if scale != 0 else 0,
                   "eta_per_point": per_point.tolist(), "eta_se_per_point": per_point_se}
            for label, mask in (("standing", greedy < STUCK), ("moving", greedy >= STUCK)):
                # the deterministic controller stands still (a fixed point of the closed loop) or moves
                if n_points > 1 and mask.sum() > 1:
                    g, g_se = (mean_se(per_point[mask] - greedy[mask])[key] for key in ("mean", "se"))
                    row[f"gain_{label}"] = {"points": int(mask.sum()), "mean": float(g), "se": float(g_se)}
            table.append(row)

    print(f"{'w':<20} {'noise':<26} {'std':>5}  {'η (m/step)':>18}  {'η − η(σ=0)':>18}  better/points")
    for row in table:
        std = "own" if row["std"] is None else f"{row['std']:g}"
        print(f"{row['set']:<20} {row['noise']:<26} {std:>5}  {row['eta_mean']:>8.4f} ± {row['eta_se']:.4f}"
              f"  {row['gain_over_deterministic_mean']:>+8.4f} ± {row['gain_over_deterministic_se']:.4f}"
              f"  {row['points_with_gain']}/{row['points']}" + "".join(
                  f"  {label}: {row[f'gain_{label}']['mean']:+.4f} ± {row[f'gain_{label}']['se']:.4f}"
                  f" ({row[f'gain_{label}']['points']})" for label in ("standing", "moving") if f"gain_{label}" in row))
    runs = {}
    for set_name, entry in sets.items():
        source = entry["source"]
        if source is not None:
            k = len(entry["w"])
            runs[set_name] = {key: source[key] for key in ("run", "seed", "steps", "trials", "hparams")} | {
                "w": entry["w"].tolist(),
                "final_average_reward_own_exploration": mean_se(source["final_average_reward"][:k])["mean"],
                "greedy_average_reward": mean_se(source["greedy_average_reward"][:k])["mean"]}
            if "own_std" in entry:
                runs[set_name]["own_final_std"] = entry["own_std"].tolist()
    return {"experiment": "noise", "steps": args.steps, "transient": args.transient, "seed": args.seed,
            "replicas": args.replicas, "optimum_replicas": args.optimum_replicas,
            "optimum_w": optimum_params().tolist(), "runs": runs, "rows": table, "wall_seconds": wall}


# ----------------------------------------------------------------------------- b. saturation

class FlatSigmoid(Callback):
    """Per window, the fraction of steps whose sigmoid slope u_i(1 − u_i) is below SLOPE_THRESHOLD, for
    the executed controller (u = ψ(s, w̃) for a parameter-based learner, ψ(s, w) at the w that drew u_t
    for a control-based one) and for the mean controller ψ(s, w) at that w.

    That w is θ between the learner's ``act``/``ask`` (where NAC(u) may update θ) and its
    ``learn``/``tell`` (where GPOMDP learners do); the loop has no hook there, so ``on_start`` wraps the
    learner's draw to keep a copy of w, and ``on_end`` removes the wrapper.
    """

    def __init__(self, trials: int, windows: int, n_controls: int):
        self.flat_executed = np.zeros((trials, windows, n_controls))  # per control
        self.flat_any, self.flat_all, self.flat_mean_any = (np.zeros((trials, windows)) for _ in range(3))

    def on_start(self, chunk, start: int) -> None:
        learner = chunk.learner
        self.parameter_based = is_parameter_based(learner)
        name = "ask" if self.parameter_based else "act"
        draw = getattr(learner, name)

        def drawn(*args):
            value = draw(*args)
            self.mean_params = learner.mean_params.copy()
            return value

        setattr(learner, name, drawn)
        self.wrapped = name

    def on_step(self, chunk, t, s, u, r) -> None:
        controller = chunk.plan.controller
        mean_u = controller(s, self.mean_params)
        executed_u = u if self.parameter_based else mean_u  # npg-w: u = ψ(s, w̃) exactly
        flat = executed_u * (1.0 - executed_u) < SLOPE_THRESHOLD
        j = t // chunk.plan.config.window
        self.flat_executed[:, j] += flat
        self.flat_any[:, j] += flat.any(axis=1)
        self.flat_all[:, j] += flat.all(axis=1)
        self.flat_mean_any[:, j] += (mean_u * (1.0 - mean_u) < SLOPE_THRESHOLD).any(axis=1)

    def on_end(self, chunk) -> None:
        if getattr(self, "wrapped", None):
            delattr(chunk.learner, self.wrapped)  # the class's method again


def _over_trials(values) -> tuple[np.ndarray, np.ndarray]:
    """(mean, s.e.) over trials (axis 0), the s.e. by ``npgpe.experiments.stats.standard_error``."""
    values = np.asarray(values, dtype=float)
    return values.mean(axis=0), np.asarray(standard_error(values))


def saturation(args) -> dict:
    windows = -(-args.steps // args.window)
    checks = {}
    for run_dir in args.check_run or []:
        path = Path(run_dir) / "result.json"
        if not path.is_file():
            raise UsageError(f"{run_dir}: not a finished run directory (no result.json)")
        checks[current_keys(json.loads(path.read_text())).get("learner")] = run_dir
    methods = []
    for agent in args.agents:
        started = time.perf_counter()
        try:  # the runner's plan and loop: the same trials as npgpe train with this seed
            plan = Plan.resolve(RunConfig(task="crawler", learner=agent, steps=args.steps, trials=args.trials,
                                          seed=args.seed, window=args.window, workers=1, greedy_steps=0))
        except ValueError as error:
            raise UsageError(f"saturation: {error}") from None
        seen = FlatSigmoid(args.trials, windows, plan.controller.n_controls)
        result = train_chunk(plan, callbacks=[seen])
        parameter_based = seen.parameter_based
        counts = np.minimum(args.window, args.steps - np.arange(windows) * args.window)
        flat_executed = seen.flat_executed / counts[None, :, None]
        flat_any, flat_all, flat_mean_any = (a / counts[None, :] for a in (seen.flat_any, seen.flat_all,
                                                                             seen.flat_mean_any))
        reward = result["window_reward"]  # the loop's curve: the mean reward per window
        final_w = result["final_mean_params"]
        identical = None
        if agent in checks:
            reference = learned_params(checks[agent], agent)
            k = min(args.trials, reference["trials"])
            identical = bool(reference["seed"] == args.seed and reference["steps"] == args.steps
                             and np.array_equal(reference["w"][:k], final_w[:k]))
        methods.append({
            "agent": agent, "hparams": result["hparams"],
            "executed": "w̃ (sampled)" if parameter_based else "w (mean)",
            "window_end_steps": np.minimum((np.arange(windows) + 1) * args.window, args.steps).tolist(),
            "flat_any": _over_trials(flat_any)[0].tolist(), "flat_any_se": _over_trials(flat_any)[1].tolist(),
            "flat_all": _over_trials(flat_all)[0].tolist(), "flat_all_se": _over_trials(flat_all)[1].tolist(),
            "flat_per_control": _over_trials(flat_executed)[0].tolist(),
            "flat_mean_controller_any": _over_trials(flat_mean_any)[0].tolist(),
            "flat_mean_controller_any_se": _over_trials(flat_mean_any)[1].tolist(),
            "reward": _over_trials(reward)[0].tolist(), "reward_se": _over_trials(reward)[1].tolist(),
            "flat_any_per_trial_last_window": flat_any[:, -1].tolist(),
            "final_mean_params": final_w.tolist(),
            "largest_exploration_std_end": float(result["scale_path"][:, -1].max(axis=1).mean()),
            "same_final_w_as_run": identical, "wall_seconds": time.perf_counter() - started,
            **({"stopped": result["stopped"]} if result["stopped"] else {})})
        print(f"{agent} done in {methods[-1]['wall_seconds']:.0f} s" + (
            "" if identical is None else f"; final w identical to {checks[agent]}: {identical}"), file=sys.stderr)

    marks = sorted({min(windows, max(1, round(windows * q))) - 1 for q in args.marks})
    steps_axis = methods[0]["window_end_steps"]
    print("fraction of steps with u_i(1 − u_i) < 0.02 for at least one control i (executed parameters), "
          "mean ± s.e. over trials; [both controls]; {mean controller ψ(s, w)}")
    print(f"{'steps':>7}  " + "  ".join(f"{m['agent']:^34}" for m in methods))
    for i in marks:
        cells = [f"{m['flat_any'][i]:.3f} ± {m['flat_any_se'][i]:.3f} [{m['flat_all'][i]:.3f}] "
                 f"{{{m['flat_mean_controller_any'][i]:.3f}}}" for m in methods]
        print(f"{steps_axis[i]:>7}  " + "  ".join(f"{c:^34}" for c in cells))
    return {"experiment": "saturation", "slope_threshold": SLOPE_THRESHOLD, "trials": args.trials,
            "steps": args.steps, "seed": args.seed, "window": args.window, "table_windows": marks,
            "methods": methods}


# ----------------------------------------------------------------------------- c. estimator quality

def frozen_learn(learner, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``tell(r)`` / ``learn(r)`` of a GPOMDP learner without moving θ: z̃, b (and npg-u's F_t) advance as there.

    Returns (r_t − b_{t−1}, z̃_t, g_t before preconditioning); learn would add α (r_t − b_{t−1}) z̃_t to θ.
    """
    raw = learner.eligibility.copy()
    baseline_used = learner.reward_baseline.value(r)[:, 0]  # b_{t−1} (a scalar baseline kind)
    learner.reinforce(r, move=False)
    return r - baseline_used, learner.trace.copy(), raw


def gradient_estimates(agent: str, w: np.ndarray, init_std: float, trials: int, burn_in: int, windows: int,
                       window: int, seed: int) -> dict[str, np.ndarray]:
    """Per-window estimates G (trials, windows, n) of the w-part, as applied and mapped to ∇_w (vanilla).

    θ = ⟨w, σ₀I⟩ is held fixed; z̃, b (and F_t) run from step 0; the first ``burn_in`` steps are
    not counted. As applied: npg-w's F⁻¹∇log μ has w-part w̃ − w (eq. (5)); npg-u's is the w-part
    of F_t⁻¹∇log π (eq. (3)). Vanilla: for npg-w the applied w-part times Σ⁻¹ = (CᵀC)⁻¹ (the
    Gaussian's Fisher matrix is block diagonal with mean block Σ⁻¹); for npg-u the same sum over the
    trace of the unpreconditioned ∇log π.
    """
    streams = [c.spawn(2) for c in np.random.SeedSequence(seed).spawn(trials)]
    controller, learner = learner_for("crawler", agent, [np.random.Generator(np.random.PCG64(s[0])) for s in streams],
                                      init_std=init_std)
    n = controller.n_params
    learner.theta[:, :n] = w
    policy = Policy(learner, controller)
    theta_at_start = learner.theta.copy()
    batch = tasks.make_trials("crawler", [np.random.Generator(np.random.PCG64(s[1])) for s in streams])
    applied = np.zeros((trials, windows, n))
    vanilla = np.zeros((trials, windows, n))
    vanilla_trace = np.zeros((trials, n))
    if agent == "npg-w":
        covariance = learner.distribution.from_theta(learner.theta, n).cov  # Σ = CᵀC
    for t in range(burn_in + windows * window):
        s = controller.state_from_observation(batch.observe())
        r = batch.step(policy.act(s))
        advantage, trace, raw = frozen_learn(learner, r)
        step = advantage[:, None] * trace[:, :n]
        if agent == "npg-w":
            vanilla_step = np.linalg.solve(covariance, step[:, :, None])[:, :, 0]
        else:
            vanilla_trace = learner.hparams["beta"] * vanilla_trace + raw[:, :n]
            vanilla_step = advantage[:, None] * vanilla_trace
        if t >= burn_in:
            j = (t - burn_in) // window
            applied[:, j] += step
            vanilla[:, j] += vanilla_step
    if not np.array_equal(learner.theta, theta_at_start):
        raise RuntimeError(f"{agent}: θ moved although the estimator is frozen")
    return {"applied": applied, "vanilla": vanilla}


def _snr(estimates: np.ndarray) -> float:
    flat = estimates.reshape(-1, estimates.shape[-1])
    mean = flat.mean(axis=0)
    return float(np.sqrt(mean @ mean / np.trace(np.cov(flat, rowvar=False))))


def estimator_quality(estimates: np.ndarray, rng: np.random.Generator, draws: int = 500) -> dict:
    """Signal-to-noise of one window's estimate G (trials, windows, n).

    ḡ = the mean over all windows; Σ̂ = their covariance (pooled over trials and windows).
    SNR = ‖ḡ‖ / √tr Σ̂ (one window's signal over its noise); debiased, ‖ḡ‖² is replaced by
    ‖ḡ‖² − Σ_i se_i², se_i the standard error of ḡ_i from the spread of the trial means (windows of
    one trial are correlated, trials are independent). 1/SNR² = windows needed before the averaged
    estimate's noise falls to its signal. z_i = ḡ_i / se_i per component. snr_se: bootstrap over trials.
    """
    trials, windows, n = estimates.shape
    flat = estimates.reshape(-1, n)
    mean = flat.mean(axis=0)
    noise = np.trace(np.cov(flat, rowvar=False))
    se = estimates.mean(axis=1).std(axis=0, ddof=1) / np.sqrt(trials)
    signal = float(mean @ mean)
    debiased = max(signal - float(se @ se), 0.0)
    return {"mean": mean.tolist(), "se": se.tolist(), "z": (mean / se).tolist(),
            "norm_of_mean": float(np.sqrt(signal)), "sqrt_trace_cov": float(np.sqrt(noise)),
            "snr": float(np.sqrt(signal / noise)), "snr_debiased": float(np.sqrt(debiased / noise)),
            "snr_se": float(np.std([_snr(estimates[rng.integers(0, trials, trials)]) for _ in range(draws)], ddof=1)),
            "components_with_abs_z_above_2": int((np.abs(mean / se) > 2).sum()),
            "windows_to_resolve": float(noise / debiased) if debiased > 0 else float("inf")}


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def bootstrap_cosine(a: np.ndarray, b: np.ndarray, rng: np.random.Generator, draws: int = 500) -> tuple[float, float]:
    """cos(ḡ_a, ḡ_b) and its bootstrap s.e., resampling each method's trials (independent runs)."""
    ma, mb = a.mean(axis=1), b.mean(axis=1)  # trial means (trials, n)
    values = [_cosine(ma[rng.integers(0, len(ma), len(ma))].mean(0), mb[rng.integers(0, len(mb), len(mb))].mean(0))
              for _ in range(draws)]
    return _cosine(ma.mean(0), mb.mean(0)), float(np.std(values, ddof=1))


def snr(args) -> dict:
    points = {"w = 0": np.zeros(controller_for("crawler").n_params)}
    if args.npg_u_run:
        npg_u = learned_params(args.npg_u_run, "npg-u")
        if max(args.points) >= npg_u["trials"]:
            raise UsageError(f"snr: --points {max(args.points)} outside the run's {npg_u['trials']} trials")
        for k in args.points:
            points[f"NPG(u)'s learned w, trial {k}"] = npg_u["w"][k]
    configs = [("npg-w", s) for s in args.npg_w_stds] + [("npg-u", s) for s in args.npg_u_stds]
    rng = np.random.Generator(np.random.PCG64(args.seed))
    snr_rng = np.random.Generator(np.random.PCG64(args.seed + 1))
    rows = []
    started = time.perf_counter()
    for p, (point_name, w) in enumerate(points.items()):
        estimates = {}
        for c, (agent, std) in enumerate(configs):
            estimates[(agent, std)] = gradient_estimates(agent, w, std, args.trials, args.burn_in, args.windows,
                                                         args.window, args.seed + 1000 * p + c)
            rows.append({"point": point_name, "w": w.tolist(), "agent": agent, "init_std": std,
                         "applied": estimator_quality(estimates[(agent, std)]["applied"], snr_rng),
                         "vanilla": estimator_quality(estimates[(agent, std)]["vanilla"], snr_rng)})
        cosines = []
        for a, b in [(x, y) for i, x in enumerate(configs) for y in configs[i + 1:] if x[0] != y[0]]:
            for space in ("vanilla", "applied"):
                value, se = bootstrap_cosine(estimates[a][space], estimates[b][space], rng)
                cosines.append({"a": list(a), "b": list(b), "space": space, "cosine": value, "cosine_se": se})
        rows.append({"point": point_name, "cosines": cosines})
    wall = time.perf_counter() - started

    print(f"per-window estimate of the w-gradient, {args.window} steps, θ frozen, {args.trials} trials × "
          f"{args.windows} windows; SNR = ‖ḡ‖/√tr Σ̂ (debiased); |z| > 2 of 6; windows to resolve")
    for row in rows:
        if "cosines" in row:
            for cos in row["cosines"]:
                print(f"    cos({cos['a'][0]} σ₀={cos['a'][1]}, {cos['b'][0]} σ₀={cos['b'][1]}) {cos['space']}: "
                      f"{cos['cosine']:+.2f} ± {cos['cosine_se']:.2f}")
            continue
        q = row["applied"]
        v = row["vanilla"]
        print(f"{row['point']:<30} {row['agent']:<6} σ₀={row['init_std']:<4g} SNR {q['snr']:.3f} ± {q['snr_se']:.3f}"
              f" ({q['snr_debiased']:.3f})  |z|>2: {q['components_with_abs_z_above_2']}/6  "
              f"windows {q['windows_to_resolve']:.3g}  vanilla SNR {v['snr']:.3f} ± {v['snr_se']:.3f}")
    return {"experiment": "snr", "trials": args.trials, "windows": args.windows, "window": args.window,
            "burn_in": args.burn_in, "seed": args.seed, "rows": rows, "wall_seconds": wall}


# ----------------------------------------------------------------------------- command line

def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not np.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    value = _non_negative_float(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="crawler_mechanism.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    a = sub.add_parser("noise", help="η of the exploring policy against the exploration scale at fixed w")
    a.add_argument("--npg-w-run", type=Path, help="an npgpe train run of npg-w on the crawler")
    a.add_argument("--npg-u-run", type=Path, help="an npgpe train run of npg-u on the crawler")
    a.add_argument("--no-optimum", action="store_true", help="leave out the CMA-ES optimum")
    a.add_argument("--points", type=_positive, default=16, help="learned w's per run: its first trials")
    a.add_argument("--parameter-stds", type=_non_negative_float, nargs="+", default=[0, 0.1, 0.3, 1, 2, 3])
    a.add_argument("--control-stds", type=_non_negative_float, nargs="+", default=[0.03, 0.1, 0.2, 0.3, 0.5])
    a.add_argument("--replicas", type=_positive, default=4, help="noisy rollouts per learned w and scale")
    a.add_argument("--optimum-replicas", type=_positive, default=24)
    a.add_argument("--steps", type=_positive, default=450)
    a.add_argument("--transient", type=_non_negative_int, default=50, help="first steps not counted")
    a.add_argument("--seed", type=_non_negative_int, default=7100)

    b = sub.add_parser("saturation", help="fraction of steps with a flat sigmoid along the run, per method")
    b.add_argument("--learners", "--agents", dest="agents", nargs="+", default=["npg-w", "npg-u", "nac-u"])
    b.add_argument("--trials", type=_positive, default=16)
    b.add_argument("--steps", type=_positive, default=20000)
    b.add_argument("--seed", type=_non_negative_int, default=7000)
    b.add_argument("--window", type=_positive, default=200, help="steps per curve point")
    b.add_argument("--marks", type=_positive_float, nargs="+", default=[0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0],
                   help="fractions of the run shown in the table")
    b.add_argument("--check-run", type=Path, action="append",
                   help="an npgpe train run with the same seed and steps: its final w must be reproduced")

    c = sub.add_parser("snr", help="signal-to-noise of the per-window w-gradient estimate, θ frozen")
    c.add_argument("--npg-u-run", type=Path, help="an npgpe train run of npg-u: its learned w's are test points")
    c.add_argument("--points", type=_non_negative_int, nargs="+", default=[0, 1, 2], help="trials of that run")
    c.add_argument("--npg-w-stds", type=_positive_float, nargs="+", default=[default_hparams("npg-w", "crawler")["init_std"]])
    c.add_argument("--npg-u-stds", type=_positive_float, nargs="+", default=[default_hparams("npg-u", "crawler")["init_std"]])
    c.add_argument("--trials", type=_positive, default=24)
    c.add_argument("--windows", type=_positive, default=8)
    c.add_argument("--window", type=_positive, default=200)
    c.add_argument("--burn-in", type=_non_negative_int, default=100)
    c.add_argument("--seed", type=_non_negative_int, default=7200)

    for p in (a, b, c):
        p.add_argument("--out", type=Path, help="JSON output (default docs/results/mechanism_<name>.json)")
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if args.command == "noise" and args.transient >= args.steps:
            raise UsageError(f"noise: --transient {args.transient} must be below --steps {args.steps}")
        if args.command == "saturation":
            for agent in args.agents:
                if agent not in ("npg-w", "npgpe", "npg-w-diag", "vpg-w", "npg-u", "vpg-u", "nac-u"):
                    raise UsageError(f"saturation: unknown learner {agent!r}")
        started = time.perf_counter()
        payload = {"noise": noise, "saturation": saturation, "snr": snr}[args.command](args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    payload["total_wall_seconds"] = time.perf_counter() - started
    payload["command"] = "python tools/crawler_mechanism.py " + " ".join(sys.argv[1:] if argv is None else argv)
    path = _write(args.command, payload, args.out)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
