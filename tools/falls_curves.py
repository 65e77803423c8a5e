"""Learning curves of several crawler_falls measurements side by side: the trial-mean window reward with its
standard error, its value at given steps, and where one learner's mean passes another's for good.

    python tools/falls_curves.py docs/results/falls/tuned100k-npg-w-4747 docs/results/falls/tuned100k-npg-u-4747
        docs/results/falls/tuned100k-nac-u-4747 [--at 2000,4000,10000,20000,50000,100000]
        [--figure docs/figures/fig4_tuned100k.png] [--out-json docs/results/fig4_tuned100k_curves.json]

Each folder is a ``tools/crawler_falls.py --out`` (its config.json, parts and summary.json). Per learner:
the mean ± s.e. over trials of the window reward at each ``--at`` step (the window ending there), the final
and greedy rewards of the summary (mean, s.e., median), its falls; per pair (A, B): the first window from which A's trial mean
stays above B's to the end (``passes_for_good_at_step``, None if it ends below), and Welch's t of the final
and greedy means. The trials are the same trial indices of one seed for every learner.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: the same SIMD kernels on every CPU)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from crawler_falls import _chunks, _parts  # noqa: E402

from npgpe.cli.common import write_out_json  # noqa: E402
from npgpe.experiments import stats  # noqa: E402


def read(folder: Path) -> dict:
    """The window rewards (trials × windows), steps axis and summary of one measurement; ValueError if incomplete."""
    stored = json.loads((folder / "config.json").read_text())
    summary = json.loads((folder / "summary.json").read_text())
    chunks = _chunks(stored["trials"], stored["part_size"])
    parts = _parts(folder, chunks)
    if len(parts) != len(chunks):
        raise ValueError(f"{folder}: {len(parts)} of {len(chunks)} parts measured")
    order = np.argsort(np.concatenate([p["trials"] for p in parts]), kind="stable")
    window_reward = np.concatenate([p["window_reward"] for p in parts])[order]
    window = int(summary["window"])
    return {"learner": summary["learner"], "hparams": summary["hparams"], "seed": summary["seed"],
            "window_reward": window_reward, "steps": window * np.arange(1, window_reward.shape[1] + 1),
            "summary": summary}


def _stats(x, median: bool = True) -> dict:
    summary = stats.mean_se(x)
    return {"mean": summary["mean"], "se": summary["se"], **({"median": float(np.median(x))} if median else {})}


def passes_for_good(a: np.ndarray, b: np.ndarray, steps: np.ndarray) -> int | None:
    """The step of the first window from which curve ``a`` stays above ``b`` to the end (None: it ends below)."""
    above = a > b
    if not above[-1]:
        return None
    below = np.flatnonzero(~above)
    return int(steps[below[-1] + 1] if below.size else steps[0])


def report(measurements: list[dict], at: list[int]) -> dict:
    out = {"learners": {}, "pairs": []}
    for m in measurements:
        steps, w, s = m["steps"], m["window_reward"], m["summary"]
        missing = [h for h in at if h not in steps]
        if missing:
            raise ValueError(f"{m['learner']}: no window ends at step(s) {missing}")
        out["learners"][m["learner"]] = {
            "hparams": m["hparams"], "seed": m["seed"], "trials": int(w.shape[0]),
            "window_reward_at": {str(h): _stats(w[:, list(steps).index(h)], median=False) for h in at},
            "final": _stats(s["final_average_reward"]["per_trial"]),
            "greedy": _stats(s["greedy_reward"]["per_trial"]),
            "falls": len(s["falls"])}
    for a, b in itertools.permutations(measurements, 2):
        out["pairs"].append({
            "a": a["learner"], "b": b["learner"],
            "passes_for_good_at_step": passes_for_good(a["window_reward"].mean(0), b["window_reward"].mean(0), a["steps"]),
            "final_welch_t": stats.welch_t(a["summary"]["final_average_reward"]["per_trial"],
                                     b["summary"]["final_average_reward"]["per_trial"]),
            "greedy_welch_t": stats.welch_t(a["summary"]["greedy_reward"]["per_trial"], b["summary"]["greedy_reward"]["per_trial"])})
    return out


def figure(measurements: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for m in measurements:
        w = m["window_reward"]
        mean, se = w.mean(0), stats.standard_error(w, axis=0)
        hp = ", ".join(f"{k} {v:g}" for k, v in m["hparams"].items())
        ax.plot(m["steps"], mean, label=f"{m['learner']} ({hp})")
        ax.fill_between(m["steps"], mean - se, mean + se, alpha=0.3)
    seed, trials = measurements[0]["seed"], measurements[0]["window_reward"].shape[0]
    ax.set(xlabel="agent steps", ylabel="window reward (m per step), mean ± s.e.",
           title=f"crawler, {trials} trials, seed {seed}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--at", default="2000,4000,10000,20000,50000,100000", help="comma-separated steps")
    parser.add_argument("--figure", type=Path)
    parser.add_argument("--out-json", type=Path)
    args = parser.parse_args(argv)
    try:
        at = [int(h) for h in args.at.split(",") if h.strip()]
        measurements = [read(f) for f in args.folders]
        result = report(measurements, at)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for name, r in result["learners"].items():
        curve = ", ".join(f"{h}: {v['mean']:.4f}" for h, v in r["window_reward_at"].items())
        print(f"{name}: {curve}; final {r['final']['mean']:.4f} ± {r['final']['se']:.4f}, "
              f"greedy {r['greedy']['mean']:.4f} ± {r['greedy']['se']:.4f}, {r['falls']} falls")
    for p in result["pairs"]:
        print(f"{p['a']} over {p['b']} for good from step {p['passes_for_good_at_step']}; "
              f"Welch t final {p['final_welch_t']:+.2f}, greedy {p['greedy_welch_t']:+.2f}")
    if args.figure:
        try:
            figure(measurements, args.figure)
        except OSError as error:
            print(f"error: cannot write {args.figure}: {error.strerror or error}", file=sys.stderr)
            return 2
    return write_out_json(args.out_json, result) if args.out_json else 0


if __name__ == "__main__":
    sys.exit(main())
