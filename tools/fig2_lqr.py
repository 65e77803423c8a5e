"""Figure 2 of the paper on the 1-D LQR: learning curves of NPG(w), NPG(u), VPG(w), VPG(u) and the
1σ sampling areas of parameter- and control-based exploration.

Left: mean ± standard error over trials of the windowed average reward (window = steps/100), with
the empirical optimum (``tasks.lqr.EMPIRICAL_OPTIMUM``, mean reward under w*). Center / right: the
1σ sampling region in state–control space (s, u) and state–parameter space (s, w):

    parameter-based  w̃ ~ N(w, σ_w²), u = s·w̃:   u ∈ s(w ± σ_w) (a cone),   w ∈ w ± σ_w (a band)
    control-based    u ~ N(s·w, σ_u²):           u ∈ s·w ± σ_u (a band),   w_eq = u/s ∈ w ± σ_u/|s|

filled at the initial θ (w₀ = 0, σ₀ = 0.5 for both) and outlined at the trial-mean θ at the end of
NPG(w) and NPG(u) runs.

Every learner runs through ``npgpe.training.train_all`` with its default LQR hyper-parameters
(``npgpe.default_hparams(name, "lqr")``), the same seed, and so the same environment-noise
stream per trial for all four (trial k's env generator depends only on the seed and k); the
comparisons below are therefore paired over trials.

Numbers written to the JSON, per method (mean ± s.e. over trials):
    final_average_reward   mean reward over the last 10 % of steps (the runner's tail average)
    run_average_reward     mean reward over the whole run (a convergence-speed measure)
    final_gain             w at the end
    greedy_average_reward  mean reward of u = w s without exploration, 2000 steps from s = 0
    steps_to_within_X      "within X % of the optimum" means a windowed reward ≥ (1 + X/100)·optimum
                           (optimum < 0): reached = end of the first window, at or after the
                           trial-mean curve's lowest window, whose trial-mean reward gets there (the
                           first windows start at s = 0 and look good before the state spreads);
                           stays = end of the first window from which the trial-mean reward never
                           falls below it again; null = never.
and paired differences (per-trial, mean ± s.e.) for each claim of section 4.2.

    python tools/fig2_lqr.py [--trials 100] [--steps 20000] [--workers 2] [--seed 0]
        [--out-json docs/results/fig2_lqr.json] [--out-dir docs/figures]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

from npgpe import training as runner
from npgpe.training import default_hparams
from npgpe.experiments.stats import mean_se, standard_error
from npgpe.training import write_json
from tasks import lqr

ROOT = Path(__file__).resolve().parents[1]
AGENTS = ("npg-w", "npg-u", "vpg-w", "vpg-u")
NAMES = {"npg-w": "NPG(w)", "npg-u": "NPG(u)", "vpg-w": "VPG(w)", "vpg-u": "VPG(u)"}
COLORS = {"npg-w": "C3", "npg-u": "C0", "vpg-w": "C1", "vpg-u": "C2"}
TOLERANCES = (5, 10)  # per cent of |optimum|
# (claim, better, worse): each compared on run-average and final reward, paired over trials
CLAIMS = (
    ("parameter-based beats control-based (natural)", "npg-w", "npg-u"),
    ("parameter-based beats control-based (vanilla)", "vpg-w", "vpg-u"),
    ("natural beats vanilla (parameter-based)", "npg-w", "vpg-w"),
    ("natural beats vanilla (control-based)", "npg-u", "vpg-u"),
    ("NPG(w) best: vs NPG(u)", "npg-w", "npg-u"),
    ("NPG(w) best: vs VPG(w)", "npg-w", "vpg-w"),
    ("NPG(w) best: vs VPG(u)", "npg-w", "vpg-u"),
)


def steps_to(curve: np.ndarray, steps_axis: np.ndarray, threshold: float) -> dict:
    """When the trial-mean curve gets to ≥ threshold, counted from its lowest window.

    reached: end of the first window at or after the curve's minimum with curve ≥ threshold (the
    minimum excludes the first windows, which start at s = 0 and so look good before the state has
    spread); stays: end of the first window from which the curve never drops below threshold again.
    """
    above = curve >= threshold
    after = np.flatnonzero(above & (np.arange(len(curve)) >= int(np.argmin(curve))))
    reached = int(steps_axis[after[0]]) if len(after) else None
    below = np.flatnonzero(~above)
    if not above[-1]:
        stays = None
    else:
        stays = int(steps_axis[below[-1] + 1]) if len(below) else int(steps_axis[0])
    return {"threshold": threshold, "reached": reached, "stays": stays}


def _poor_trials(out: dict, optimum: float) -> dict:
    """Trials whose last-10% average reward is below 2 × optimum (at least twice the optimal cost)."""
    final = out["final_average_reward"]
    poor = np.flatnonzero(~(final >= 2.0 * optimum))
    return {"threshold": 2.0 * optimum, "count": int(len(poor)), "trials": poor.tolist(),
            "median_final_average_reward_all": float(np.median(final))}


def run_all(trials: int, steps: int, workers: int, seed: int) -> dict:
    results = {}
    for agent in AGENTS:
        config = runner.RunConfig(task="lqr", learner=agent, steps=steps, trials=trials, workers=workers, seed=seed)
        started = time.perf_counter()
        out = runner.train_all(config)
        out["tool_wall_seconds"] = time.perf_counter() - started
        out["window"] = config.window
        results[agent] = out
        print(f"{agent}: {out['tool_wall_seconds']:.1f} s, final reward "
              f"{np.nanmean(out['final_average_reward']):.4f}, w {out['final_mean_params'][:, 0].mean():.4f}"
              f"{' (DIVERGED)' if out['diverged'] else ''}", flush=True)
    return results


def summarize(results: dict, trials: int, steps: int, seed: int, workers: int) -> dict:
    optimum = lqr.EMPIRICAL_OPTIMUM
    methods = {}
    for agent, out in results.items():
        curve = out["window_reward"].mean(axis=0)
        methods[agent] = {
            "label": NAMES[agent],
            "hparams": {k: v for k, v in out["hparams"].items()},
            "diverged": bool(out["diverged"]),
            "final_average_reward": mean_se(out["final_average_reward"]),
            "run_average_reward": mean_se(out["window_reward"].mean(axis=1)),
            "final_gain": mean_se(out["final_mean_params"][:, 0]),
            "final_exploration_std": mean_se(out["scale_path"][:, -1, 0]),
            "greedy_average_reward": mean_se(out["greedy_average_reward"]),
            "median_final_average_reward": float(np.median(out["final_average_reward"])),
            "median_run_average_reward": float(np.median(out["window_reward"].mean(axis=1))),
            **{f"steps_to_within_{tol}pct": steps_to(curve, out["steps_axis"], (1 + tol / 100) * optimum)
               for tol in TOLERANCES},
            **{f"steps_to_within_{tol}pct_median_curve": steps_to(np.median(out["window_reward"], axis=0),
                                                                  out["steps_axis"], (1 + tol / 100) * optimum)
               for tol in TOLERANCES},
            "wall_seconds": out["tool_wall_seconds"],
            "runner_wall_seconds": out["wall_seconds"],
            "poor_trials": _poor_trials(out, optimum),
            "per_trial": {"final_average_reward": out["final_average_reward"].round(6).tolist(),
                          "final_gain": out["final_mean_params"][:, 0].round(6).tolist(),
                          "final_exploration_std": out["scale_path"][:, -1, 0].round(6).tolist()},
        }
    claims = []
    for claim, better, worse in CLAIMS:
        entry = {"claim": claim, "better": better, "worse": worse}
        for metric, get in (("run_average_reward", lambda o: o["window_reward"].mean(axis=1)),
                            ("final_average_reward", lambda o: o["final_average_reward"])):
            diff = mean_se(get(results[better]) - get(results[worse]))
            diff["holds"] = bool(diff["mean"] > 0)
            diff["z"] = diff["mean"] / diff["se"] if diff["se"] > 0 else float("nan")
            paired = get(results[better]) - get(results[worse])
            diff["median"] = float(np.median(paired))
            diff["fraction_of_trials_better"] = float(np.mean(paired > 0))
            entry[metric] = diff
        s_b = methods[better]["steps_to_within_5pct"]["reached"]
        s_w = methods[worse]["steps_to_within_5pct"]["reached"]
        entry["steps_to_within_5pct_reached"] = {"better": s_b, "worse": s_w,
                                                 "holds": s_b is not None and (s_w is None or s_b < s_w)}
        claims.append(entry)
    return {
        "task": "lqr", "trials": trials, "steps": steps, "seed": seed, "workers": workers,
        "window": int(results[AGENTS[0]]["window"]),
        "empirical_optimum": optimum, "optimal_gain": lqr.riccati_gain(),
        "definitions": {
            "final_average_reward": "mean reward per step over the last 10% of steps, per trial; mean ± s.e. over trials",
            "run_average_reward": "mean reward per step over all steps, per trial; mean ± s.e. over trials",
            "steps_to_within_Xpct": "threshold = (1 + X/100) * empirical optimum (optimum < 0), i.e. within X% of "
                                    "|optimum|. 'reached': end step of the first window, at or after the trial-mean "
                                    "curve's lowest window, whose trial-mean windowed reward >= threshold (the first "
                                    "windows start at s = 0 and look good before the state spreads); 'stays': end step "
                                    "of the first window from which it never drops below again; null = never",
            "poor_trials": "trials whose final_average_reward < 2 * empirical optimum",
            "claims": "paired per-trial difference better − worse (same env-noise stream per trial), mean ± s.e.; "
                      "holds = mean > 0; z = mean / se; median and fraction_of_trials_better of the paired "
                      "differences are robust to the few failed trials",
            "steps_to_within_Xpct_median_curve": "as steps_to_within_Xpct on the per-window median over trials",
        },
        "methods": methods, "claims": claims,
        "total_wall_seconds": float(sum(m["wall_seconds"] for m in methods.values())),
        "numpy": np.__version__, "python": platform.python_version(),
    }


def _bands(ax_su, ax_sw, w: float, sigma_w: float, sigma_u: float, s: np.ndarray, tag: str) -> None:
    """Filled 1σ regions: parameter-based (σ_w) and control-based (σ_u) at mean gain w."""
    param_u = (s * (w - sigma_w), s * (w + sigma_w))
    control_u = (s * w - sigma_u, s * w + sigma_u)
    control_w = (w - sigma_u / np.abs(s), w + sigma_u / np.abs(s))
    param_w = (np.full_like(s, w - sigma_w), np.full_like(s, w + sigma_w))
    for ax, p, c in ((ax_su, param_u, control_u), (ax_sw, param_w, control_w)):
        ax.fill_between(s, *p, color="C3", alpha=0.3, lw=0, label=f"parameter-based, {tag}")
        ax.fill_between(s, *c, color="C0", alpha=0.25, lw=0, label=f"control-based, {tag}")


def plot(results: dict, summary: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    optimum = summary["empirical_optimum"]
    fig, (ax_l, ax_c, ax_r) = plt.subplots(1, 3, figsize=(16, 4.8), gridspec_kw={"width_ratios": [1.4, 1, 1]})
    for agent in AGENTS:
        out = results[agent]
        wr = out["window_reward"]
        m = wr.mean(axis=0)
        se = standard_error(wr)
        x = out["steps_axis"]
        ax_l.plot(x, m, color=COLORS[agent], lw=1.3, label=NAMES[agent])
        ax_l.fill_between(x, m - se, m + se, color=COLORS[agent], alpha=0.25, lw=0)
    ax_l.axhline(optimum, color="k", ls=":", lw=1, label=f"empirical optimum ({optimum:.4f})")
    lo = min(float(np.percentile(results[a]["window_reward"].mean(axis=0), 2)) for a in AGENTS)
    ax_l.set_ylim(max(lo - 0.05, -4.0), optimum + 0.15 * abs(optimum))
    ax_l.set_xlabel("steps")
    ax_l.set_ylabel(f"average reward (window {summary['window']} steps)")
    ax_l.set_title(f"LQR, mean ± s.e. over {summary['trials']} trials")
    ax_l.legend(fontsize=8, loc="lower right")
    ax_l.grid(alpha=0.3)

    s = np.linspace(-4, 4, 801)
    s = s[s != 0]
    hp_w = default_hparams("npg-w", "lqr")
    hp_u = default_hparams("npg-u", "lqr")
    w0 = hp_w["init_mean"]
    _bands(ax_c, ax_r, w0, hp_w["init_std"], hp_u["init_std"], s,
           f"initial θ (w = {w0:g}, σ = {hp_w['init_std']:g})")
    # learned θ: each strategy at its own natural learner's final trial-mean gain and exploration std
    m = summary["methods"]
    _bands_learned(ax_c, ax_r, s, m["npg-w"]["final_gain"]["mean"], m["npg-w"]["final_exploration_std"]["mean"],
                   m["npg-u"]["final_gain"]["mean"], m["npg-u"]["final_exploration_std"]["mean"])
    wstar = summary["optimal_gain"]
    ax_c.plot(s, wstar * s, color="k", lw=0.8, ls=":", label=f"u = w*·s (w* = {wstar:.3f})")
    ax_r.axhline(wstar, color="k", lw=0.8, ls=":", label=f"w* = {wstar:.3f}")
    ax_c.set_xlabel("state s")
    ax_c.set_ylabel("control u")
    ax_c.set_ylim(-4, 4)
    ax_c.set_title("1σ sampling area, state–control space")
    ax_r.set_xlabel("state s")
    ax_r.set_ylabel("controller parameter w (control-based: w_eq = u/s)")
    ax_r.set_ylim(-3, 3)
    ax_r.set_title("1σ sampling area, state–parameter space")
    for ax in (ax_c, ax_r):
        ax.set_xlim(-4, 4)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="lower left")
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "fig2_lqr.png"]
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for agent in AGENTS:
        out = results[agent]
        w = out["param_path"][:, :, 0]
        m = w.mean(axis=0)
        se = standard_error(w)
        ax.plot(out["steps_axis"], m, color=COLORS[agent], label=NAMES[agent])
        ax.fill_between(out["steps_axis"], m - se, m + se, color=COLORS[agent], alpha=0.25, lw=0)
    ax.axhline(wstar, color="k", ls=":", lw=1, label=f"w* = {wstar:.4f}")
    ax.set_xlabel("steps")
    ax.set_ylabel("gain w (mean ± s.e.)")
    ax.set_title(f"LQR gain, {summary['trials']} trials")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out_dir / "fig2_lqr_gain.png")
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    return paths


def _bands_learned(ax_su, ax_sw, s, w_param, sigma_w, w_control, sigma_u) -> None:
    """Outlines of the 1σ regions at the learned θ: NPG(w)'s (w, σ_w) and NPG(u)'s (w, σ_u)."""
    tag_p = f"NPG(w) end (w = {w_param:.3f}, σ_w = {sigma_w:.3f})"
    tag_c = f"NPG(u) end (w = {w_control:.3f}, σ_u = {sigma_u:.3f})"
    curves = {
        ax_su: ((s * (w_param - sigma_w), s * (w_param + sigma_w)), (s * w_control - sigma_u, s * w_control + sigma_u)),
        ax_sw: ((np.full_like(s, w_param - sigma_w), np.full_like(s, w_param + sigma_w)),
                (w_control - sigma_u / np.abs(s), w_control + sigma_u / np.abs(s))),
    }
    for ax, (p, c) in curves.items():
        for i, y in enumerate(p):
            ax.plot(s, y, color="C3", ls="--", lw=1.2, label=tag_p if i == 0 else None)
        for i, y in enumerate(c):
            ax.plot(s, y, color="C0", ls="--", lw=1.2, label=tag_c if i == 0 else None)


def _fmt(m: dict, digits: int = 4) -> str:
    return f"{m['mean']:.{digits}f} ± {m['se']:.{digits}f}"


def table(summary: dict) -> str:
    lines = ["| method | α | final avg reward (last 10%) | run avg reward | final w | greedy reward | "
             "steps to ≥1.05·opt (reached / stays) | steps to ≥1.10·opt (reached / stays) | poor trials | wall s |",
             "|" + "---|" * 10]
    for agent, m in summary["methods"].items():
        s5, s10 = m["steps_to_within_5pct"], m["steps_to_within_10pct"]
        lines.append(f"| {m['label']} | {m['hparams']['alpha']:g} | {_fmt(m['final_average_reward'])} | "
                     f"{_fmt(m['run_average_reward'])} | {_fmt(m['final_gain'])} | {_fmt(m['greedy_average_reward'])} | "
                     f"{s5['reached']} / {s5['stays']} | {s10['reached']} / {s10['stays']} | {m['poor_trials']['count']} | "
                     f"{m['wall_seconds']:.1f} |")
    lines += ["", "| method | median final | median run avg | steps to ≥1.05·opt, median curve (reached / stays) |",
              "|---|---|---|---|"]
    for agent, m in summary["methods"].items():
        s5 = m["steps_to_within_5pct_median_curve"]
        lines.append(f"| {m['label']} | {m['median_final_average_reward']:.4f} | {m['median_run_average_reward']:.4f} | "
                     f"{s5['reached']} / {s5['stays']} |")
    lines += ["", "| claim | better − worse | Δ run avg reward (z) [median, P(better)] | Δ final reward (z) "
              "[median, P(better)] | 5% reached |", "|" + "---|" * 5]
    for c in summary["claims"]:
        ra, fa, st = c["run_average_reward"], c["final_average_reward"], c["steps_to_within_5pct_reached"]
        lines.append(f"| {c['claim']} | {NAMES[c['better']]} − {NAMES[c['worse']]} | "
                     f"{_fmt(ra)} ({ra['z']:.1f}) [{ra['median']:.4f}, {ra['fraction_of_trials_better']:.2f}] | "
                     f"{_fmt(fa)} ({fa['z']:.1f}) [{fa['median']:.4f}, {fa['fraction_of_trials_better']:.2f}] | "
                     f"{st['better']} vs {st['worse']} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-json", type=Path, default=ROOT / "docs/results/fig2_lqr.json")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "docs/figures")
    parser.add_argument("--save-raw", type=Path, default=None, help="also save the runners' arrays to this .npz")
    args = parser.parse_args(argv)

    started = time.perf_counter()
    results = run_all(args.trials, args.steps, args.workers, args.seed)
    summary = summarize(results, args.trials, args.steps, args.seed, args.workers)
    if args.save_raw is not None:
        np.savez_compressed(args.save_raw, **{f"{agent}/{key}": np.asarray(value) for agent, out in results.items()
                                              for key, value in out.items() if isinstance(value, np.ndarray)})
    paths = plot(results, summary, args.out_dir)
    summary["tool_wall_seconds"] = time.perf_counter() - started
    args.out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out_json, summary)
    print(table(summary))
    print(f"wall {summary['tool_wall_seconds']:.1f} s; wrote {args.out_json}, " + ", ".join(map(str, paths)))
    return summary


if __name__ == "__main__":
    main()
