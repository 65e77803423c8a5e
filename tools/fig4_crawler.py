"""Figure 4 of the paper on the crawler: NPG(w) vs NPG(u) and NAC(u), and the controller paths.

Every learner runs through ``npgpe.training.train_all`` with its crawler defaults
(``npgpe.default_hparams(name, "crawler")``, set by tools/tune_crawler.py) as the paper defines it
(``PAPER``: NPG(u)'s Fisher by eq. (3)'s 1/t, not the crawler default's κ of docs/FALLS.md), the same
seed for all three (report seed, never a tuning seed) and so the same trial index → same
generators spawned per trial.

Left: mean ± s.e. over trials of the windowed average reward (m per 0.2 s agent step; window =
steps/100), with the empirical optimum of docs/results/crawler_optimum.json
("best_average_reward", m per step) drawn only when that file exists.
Center / right: the controller path of NPG(w) / NPG(u), normalised as in the Fig. 4 caption with
gain_i = ‖w_i‖ = sqrt(Σ_j w_ij²) (the caption's sqrt(Σ_j w_ij) is read as the Euclidean norm) and
weight_ij = w_ij / gain_i, j over the inputs [o₁, o₂, 1]. Plotted: the trial mean of the per-trial
normalised quantities (each trial is normalised first, then averaged).

Numbers written to the JSON, per method (mean ± s.e. over trials):
    final_average_reward   mean reward per step over the last 10 % of steps (m/step)
    run_average_reward     mean reward per step over the whole run (a learning-speed measure)
    greedy_speed           forward speed (m/s) of the final mean controller without exploration,
                           500 steps from the initial state (greedy mean reward / 0.2 s)
    steps_to_95            the end of the first window at which the trial-mean windowed reward
                           reaches 95 % of the reference level ("reached"), and the end of the first
                           window from which it never falls below it again ("stays"); null = never.
                           Reference: the empirical optimum if crawler_optimum.json exists, else
                           the best method's trial-mean final average reward (stated in the JSON).
    wall_seconds           per method and in total.

    python tools/fig4_crawler.py [--trials 100] [--steps 20000] [--workers 2] [--seed 0]
        [--out-json docs/results/fig4_crawler.json] [--out-dir docs/figures] [--save-npz PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np

import npgpe
from npgpe import training as runner
from npgpe.training import default_hparams, final_tail_start
from npgpe.experiments.stats import mean_se, standard_error
from npgpe.training import write_json
from tasks import crawler

ROOT = Path(__file__).resolve().parents[1]
AGENTS = ("npg-w", "npg-u", "nac-u")
NAMES = {"npg-w": "NPG(w)", "npg-u": "NPG(u)", "nac-u": "NAC(u)"}
COLORS = {"npg-w": "C3", "npg-u": "C0", "nac-u": "C2"}
OPTIMUM_FILE = ROOT / "docs/results/crawler_optimum.json"
INPUTS = ("o1", "o2", "1")
PAPER = {"npg-u": {"fisher_rate": 0.0, "trust_kl": 0.0}}  # the paper's learners: eq. (3) averages with 1/t, no bound


def normalised_path(param_path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, T, 6) row-major 2×3 w → gain (K, T, 2) and weight (K, T, 2, 3), per trial."""
    w = param_path.reshape(param_path.shape[0], param_path.shape[1], 2, 3)
    gain = np.sqrt((w ** 2).sum(axis=-1))
    weight = w / np.where(gain > 0, gain, 1.0)[..., None]
    return gain, weight


def steps_to(curve: np.ndarray, steps_axis: np.ndarray, threshold: float) -> dict:
    above = curve >= threshold
    reached = int(steps_axis[np.argmax(above)]) if above.any() else None
    stays = None
    if above[-1]:
        last_below = np.flatnonzero(~above)
        stays = int(steps_axis[last_below[-1] + 1]) if len(last_below) else int(steps_axis[0])
    return {"reached": reached, "stays": stays}


def run_all(trials: int, steps: int, workers: int, seed: int) -> dict:
    results = {}
    for agent in AGENTS:
        config = runner.RunConfig(task="crawler", learner=agent, steps=steps, trials=trials, seed=seed,
                                  hparams={**default_hparams(agent, "crawler"), **PAPER.get(agent, {})},
                                  workers=workers)
        started = time.perf_counter()
        results[agent] = runner.train_all(config)
        results[agent]["tool_wall_seconds"] = time.perf_counter() - started
        print(f"{NAMES[agent]}: final {results[agent]['final_average_reward'].mean():+.5f} m/step, "
              f"{results[agent]['tool_wall_seconds']:.0f} s", flush=True)
    return results


def summarize(results: dict, trials: int, steps: int, seed: int, workers: int) -> dict:
    optimum = None
    if OPTIMUM_FILE.exists():
        optimum = float(json.loads(OPTIMUM_FILE.read_text())["best_average_reward"])
    finals = {a: float(r["final_average_reward"].mean()) for a, r in results.items()}
    if optimum is not None:
        reference = {"level": optimum, "source": "empirical optimum, docs/results/crawler_optimum.json"}
    else:
        best = max(finals, key=finals.get)
        reference = {"level": finals[best], "source": f"best method's trial-mean final average reward ({NAMES[best]}); "
                                                        "no crawler_optimum.json when this ran"}
    summary = {
        "task": "crawler", "trials": trials, "steps": steps, "seed": seed, "workers": workers,
        "window": int(results[AGENTS[0]]["steps_axis"][0]),
        "units": "rewards in m per 0.2 s agent step; greedy speed in m/s",
        "scripted_gait_reference": {"m_per_step": 0.045, "m_per_s": 0.226},
        "empirical_optimum": optimum, "steps_to_95_reference": reference,
        "param_path_definition": "trial mean of per-trial gain_i = ||w_i|| and weight_ij = w_ij / gain_i",
        "methods": {}, "machine": platform.processor() or platform.machine(),
    }
    for agent, r in results.items():
        curve = r["window_reward"].mean(axis=0)
        gain, weight = normalised_path(r["param_path"])
        summary["methods"][agent] = {
            "name": NAMES[agent],
            "hparams": r["hparams"],
            "diverged": bool(r["diverged"]),
            "final_average_reward": mean_se(r["final_average_reward"]),
            "run_average_reward": mean_se(r["window_reward"].mean(axis=1)),
            "greedy_speed": mean_se(r["greedy_average_reward"] / crawler.CONTROL_PERIOD),
            "trials_final_above_half_scripted": int((r["final_average_reward"] > 0.0225).sum()),
            "trials_final_below_0.005": int((r["final_average_reward"] < 0.005).sum()),
            "steps_to_95": steps_to(curve, r["steps_axis"], 0.95 * reference["level"]),
            "curve_at": {str(int(s)): float(curve[i]) for i, s in enumerate(r["steps_axis"])
                         if (i + 1) % 10 == 0},
            "final_gain": [mean_se(gain[:, -1, i]) for i in range(2)],
            "final_weight": [[mean_se(weight[:, -1, i, j]) for j in range(3)] for i in range(2)],
            "final_mean_w_trial_mean": r["final_mean_params"].mean(axis=0).tolist(),
            "wall_seconds": r["tool_wall_seconds"],
        }
    summary["total_wall_seconds"] = float(sum(r["tool_wall_seconds"] for r in results.values()))
    return summary


def paired_gain(full: np.ndarray, short: np.ndarray) -> dict:
    """Per trial, the whole run's final average reward ``full`` minus ``short``, that of its first H steps:
    mean ± s.e. over trials, and how many trials lose (issue: "final at 100 000 ≥ at 20 000")."""
    gain = full - short
    return {"gain_to_full_run": mean_se(gain), "trials_losing_to_full_run": int((gain < 0).sum()),
            "trials_falling_to_full_run": int(((short >= 0.02) & (full < 0.005)).sum())}


def at_horizons(results: dict, horizons: list[int], seed: int) -> dict:
    """The numbers a run stopped at each horizon H would report, read from the longer run: nothing in a
    trial depends on the horizon, so its first H steps are those of an H-step run. Final average
    reward = mean over the windows of the last H/10 steps (H/10 must be a multiple of the window);
    greedy speed = ``npgpe.evaluate`` of w at step H (the same evaluation the runner does)."""
    out = {}
    for agent, r in results.items():
        window = int(r["steps_axis"][0])
        rows = {}
        for h in horizons:
            start = final_tail_start(h)  # the final average of an H-step run: its last 10 % of steps
            if h % window or start % window or h > r["steps_axis"][-1]:
                raise SystemExit(f"error: horizon {h} needs H and H/10 to be multiples of the window {window}")
            tail = r["window_reward"][:, start // window: h // window].mean(axis=1)
            greedy = npgpe.evaluate("crawler", r["param_path"][:, h // window - 1], 500, seed=seed)
            rows[str(h)] = {"final_average_reward": mean_se(tail),
                            "greedy_speed": mean_se(greedy / crawler.CONTROL_PERIOD),
                            "trials_final_below_0.005": int((tail < 0.005).sum()),
                            **paired_gain(r["final_average_reward"], tail)}
        out[agent] = rows
    return out


def plot(results: dict, summary: dict, out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8), gridspec_kw={"width_ratios": [1.3, 1, 1]})
    ax = axes[0]
    for agent, r in results.items():
        x = r["steps_axis"]
        m = r["window_reward"].mean(axis=0)
        se = standard_error(r["window_reward"])
        ax.plot(x, m, color=COLORS[agent], label=NAMES[agent])
        ax.fill_between(x, m - se, m + se, color=COLORS[agent], alpha=0.25, lw=0)
    if summary["empirical_optimum"] is not None:
        ax.axhline(summary["empirical_optimum"], color="k", ls="--", lw=1, label="empirical optimum")
    ax.set_xlabel("steps")
    ax.set_ylabel("average reward (m / step)")
    ax.set_title(f"crawler, mean ± s.e. over {summary['trials']} trials")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)

    for ax, agent in zip(axes[1:], ("npg-w", "npg-u")):
        r = results[agent]
        x = r["steps_axis"]
        gain, weight = normalised_path(r["param_path"])
        styles = ("-", "--", ":")
        for i in range(2):
            for j in range(3):
                ax.plot(x, weight[:, :, i, j].mean(axis=0), color=f"C{i}", ls=styles[j],
                        label=f"weight {i + 1},{INPUTS[j]}")
        ax.set_ylim(-1.05, 1.05)
        ax.set_xlabel("steps")
        ax.set_ylabel("weight_ij = w_ij / gain_i (trial mean)")
        twin = ax.twinx()
        for i in range(2):
            twin.plot(x, gain[:, :, i].mean(axis=0), color=f"C{i}", lw=2.5, alpha=0.35, label=f"gain {i + 1}")
        twin.set_ylabel("gain_i = ||w_i|| (thick, trial mean)")
        ax.set_title(f"controller of {NAMES[agent]}")
        lines = ax.get_legend_handles_labels()
        tl = twin.get_legend_handles_labels()
        ax.legend(lines[0] + tl[0], lines[1] + tl[1], fontsize=7, loc="lower left", ncol=2)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / summary.get("figure_name", "fig4_crawler.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _fmt(m: dict, digits: int = 4) -> str:
    return f"{m['mean']:.{digits}f} ± {m['se']:.{digits}f}"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-json", type=Path, default=ROOT / "docs/results/fig4_crawler.json")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "docs/figures")
    parser.add_argument("--save-npz", type=Path, default=None, help="also save the raw curves and paths")
    parser.add_argument("--horizons", type=int, nargs="*", default=[],
                        help="also report the numbers of shorter runs (e.g. 20000 50000), read from this one")
    parser.add_argument("--figure-name", default="fig4_crawler.png")
    args = parser.parse_args(argv)

    results = run_all(args.trials, args.steps, args.workers, args.seed)
    summary = summarize(results, args.trials, args.steps, args.seed, args.workers)
    summary["command"] = (f"python tools/fig4_crawler.py --trials {args.trials} --steps {args.steps} "
                          f"--workers {args.workers} --seed {args.seed}"
                          + (f" --horizons {' '.join(map(str, args.horizons))}" if args.horizons else "")
                          + (f" --figure-name {args.figure_name}" if args.figure_name != "fig4_crawler.png" else ""))
    summary["figure_name"] = args.figure_name
    if args.horizons:
        summary["horizons"] = at_horizons(results, args.horizons, args.seed)
    path = plot(results, summary, args.out_dir)
    args.out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out_json, summary)
    if args.save_npz is not None:
        np.savez(args.save_npz, **{f"{a}/{k}": results[a][k] for a in AGENTS
                                   for k in ("window_reward", "param_path", "scale_path", "final_average_reward",
                                             "greedy_average_reward", "final_mean_params", "steps_axis")})
    for agent, m in summary["methods"].items():
        print(f"{m['name']:7s} final {_fmt(m['final_average_reward'])} m/step  greedy {_fmt(m['greedy_speed'])} m/s  "
              f"95%: {m['steps_to_95']}  {m['wall_seconds']:.0f} s")
    for agent, rows in summary.get("horizons", {}).items():
        for h, m in rows.items():
            print(f"{NAMES[agent]:7s} at {h:>6}: final {_fmt(m['final_average_reward'])} m/step  "
                  f"greedy {_fmt(m['greedy_speed'])} m/s  full run − this: {_fmt(m['gain_to_full_run'])} "
                  f"({m['trials_losing_to_full_run']} trials lose, {m['trials_falling_to_full_run']} fall)")
    print(f"total {summary['total_wall_seconds']:.0f} s; wrote {args.out_json}, {path}")
    return summary


if __name__ == "__main__":
    main()
