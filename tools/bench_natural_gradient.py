"""Per-step cost of the natural eligibility: eq. (5) (exact F_θ⁻¹, O(n³)) against eq. (3) (online FIM, O(n⁶)).

Section 3.3 of the paper: with θ = ⟨w, C⟩ of dimension d = n(n+3)/2, the natural eligibility
F_θ⁻¹∇_θ log μ of eq. (5) costs O(n³), as much as the vanilla ∇_θ log μ, whereas the running
estimate of eq. (3),

    F_t = (1 − 1/t) F_{t−1} + (1/t)(g gᵀ + λI),   then solve F_t x = g,

costs O(d²) = O(n⁴) for the rank-one update and O(d³) = O(n⁶) for the solve.

What is timed, per call (median over repeats, each repeat a timeit loop of ≥ --min-time seconds):

    eq5        natural_cholesky_gradient(ξ, C packed)         (eq. (5), the function NPG(w)'s draw calls, on θ's layout)
    vanilla    CholeskyGaussian.grad_log_prob(w̃, ξ)           (the library's ∇_θ log μ, for reference)
    eq3        NPGU.precondition(g)                           (the library's npg-u eq. (3) update + solve; g of dim d)
    eq3_update the rank-one update alone, written directly in numpy
    eq3_solve  numpy.linalg.solve(F, g) alone

each for one trial (K = 1, arrays of shape (1, ...), as the library calls them) and batched over
K trials at once (default K = 100, how the runner steps them). eq. (3) takes a g that is already
computed, so a full eq. (3) step costs eq3 + vanilla.

The library's npg-u keeps its FIM in ``NPGU.fisher`` (K, d, d) and updates it in ``precondition``,
which reads only the eligibility, ``steps`` and λI (``fisher_ridge`` times the identity, made once at
construction); the benchmark builds an NPGU on the LQR controller and gives it a (K, d, d) FIM and
the d × d λI, so eq. (3) is the library's own code at dimension d.
The direct numpy form is checked against it before timing.

BLAS/LAPACK threads are set to 1 (before numpy loads) unless the caller already set them, so the
numbers measure the algorithm on one core rather than how many idle cores there were.

    python tools/bench_natural_gradient.py [--sizes 2 3 4 6 8 11 16 22 32] [--batch 100]
        [--repeats 7] [--min-time 0.2] [--fit-from 8] [--eq5-extra 45 64 90 128] [--eq3-extra 45 64]
        [--out-json ...] [--out-png ...]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import timeit  # noqa: E402
from pathlib import Path  # noqa: E402

import npgpe  # noqa: E402, F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np  # noqa: E402

from npgpe.algorithms.distributions import (CholeskyGaussian, flatten_cholesky, natural_cholesky_gradient,  # noqa: E402
                                            theta_dim)
import tasks  # noqa: E402
from npgpe.algorithms import make_learner  # noqa: E402
from npgpe.training import controller_for
from npgpe.training import write_json

ROOT = Path(__file__).resolve().parents[1]
SIZES = (2, 3, 4, 6, 8, 11, 16, 22, 32)
RIDGE = 1e-3  # λ of eq. (3), the library's npg-u default
SERIES = ("eq5", "vanilla", "eq3", "eq3_update", "eq3_solve")
LABELS = {
    "eq5": "eq. (5) natural eligibility (library)",
    "vanilla": "vanilla ∇log μ (library)",
    "eq3": "eq. (3) FIM update + solve (library npg-u)",
    "eq3_update": "eq. (3) rank-one update only",
    "eq3_solve": "eq. (3) solve only",
}


def _distribution(rng: np.random.Generator, n: int, k: int) -> CholeskyGaussian:
    """A random N(w, CᵀC) with a well-conditioned upper-triangular C, batch of k."""
    mean = rng.standard_normal((k, n))
    chol = np.triu(0.1 * rng.standard_normal((k, n, n)), 1) + np.eye(n) * rng.uniform(0.5, 1.5, (k, 1, n))
    return CholeskyGaussian(mean, chol)


def _npgu(k: int, d: int, t0: int, rng: np.random.Generator):
    """The library's npg-u with K = k trials whose FIM is (k, d, d), warm after t0 − 1 steps."""
    learner = make_learner("npg-u", controller_for("lqr"),
                           [np.random.default_rng(i) for i in range(k)], task_defaults=tasks.get("lqr").learner_defaults, fisher_ridge=RIDGE)
    a = rng.standard_normal((2 * d, d))
    learner.fisher = np.tile(a.T @ a / (2 * d) + RIDGE * np.eye(d), (k, 1, 1))
    learner._ridge = RIDGE * np.eye(d)
    learner.steps = np.full(k, t0 - 1, dtype=np.int64)
    return learner


def _direct_update(fisher: np.ndarray, g: np.ndarray, t: float) -> np.ndarray:
    """eq. (3) written directly: (1 − 1/t)F + (1/t)(ggᵀ + λI)."""
    d = g.shape[-1]
    return (1.0 - 1.0 / t) * fisher + (1.0 / t) * (g[:, :, None] * g[:, None, :] + RIDGE * np.eye(d))


def _time(fn, repeats: int, min_time: float, budget: float) -> dict:
    """Median seconds per call of fn over ``repeats`` timeit loops of ≥ min_time each (fewer if over budget)."""
    timer = timeit.Timer(fn)
    fn()  # warm up
    per_call = max(timer.timeit(number=1), 1e-7)  # calibration: one call
    number = max(1, int(np.ceil(min_time / per_call)))
    repeats = int(max(3, min(repeats, budget // max(per_call * number, 1e-9))))
    samples = [t / number for t in timer.repeat(repeat=repeats, number=number)]
    return {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples),
            "repeats": repeats, "number": number}


def _packed(mu: CholeskyGaussian) -> np.ndarray:
    """C's upper triangle row by row, as θ holds it and NPG(w)'s draw passes it to eq. (5)."""
    return np.ascontiguousarray(flatten_cholesky(mu.mean, mu.chol)[..., mu.n:])


def bench_size(n: int, k: int, repeats: int, min_time: float, budget: float, seed: int) -> dict:
    rng = np.random.default_rng(seed + n)
    d = theta_dim(n)
    out = {"n": n, "d": d, "K": k}
    for label, batch in (("single", 1), ("batched", k)):
        mu = _distribution(rng, n, batch)
        w_tilde, xi = mu.sample(rng)
        g = flatten_cholesky(*mu.grad_log_prob(w_tilde, xi))
        packed = _packed(mu)
        learner = _npgu(batch, d, 50, rng)
        t = float(learner.steps[0] + 1)
        # the direct form must agree with the library's eq. (3) before either is timed
        natural_lib, updated = learner.precondition(g)
        direct_fisher = _direct_update(learner.fisher, g, t)
        natural_direct = np.linalg.solve(direct_fisher, g[:, :, None])[:, :, 0]
        agree = float(np.max(np.abs(natural_lib - natural_direct)) / np.max(np.abs(natural_direct)))
        if not (np.allclose(updated["fisher"], direct_fisher, rtol=1e-12, atol=0) and agree < 1e-8):
            raise AssertionError(f"n = {n}: direct eq. (3) disagrees with the library ({agree:.2e})")
        fisher = learner.fisher
        fns = {
            "eq5": lambda: natural_cholesky_gradient(xi, packed),
            "vanilla": lambda: mu.grad_log_prob(w_tilde, xi),
            "eq3": lambda: learner.precondition(g),
            "eq3_update": lambda: _direct_update(fisher, g, t),
            "eq3_solve": lambda: np.linalg.solve(direct_fisher, g[:, :, None]),
        }
        out[label] = {name: _time(fn, repeats, min_time, budget) for name, fn in fns.items()}
        out[label]["eq3_library_vs_direct_rel_diff"] = agree
    return out


def bench_eq5_only(n: int, k: int, repeats: int, min_time: float, budget: float, seed: int) -> dict:
    """eq. (5) and the vanilla eligibility alone, for n beyond the eq. (3) grid (no d × d matrices)."""
    rng = np.random.default_rng(seed + n)
    out = {"n": n, "d": theta_dim(n), "K": k}
    for label, batch in (("single", 1), ("batched", k)):
        mu = _distribution(rng, n, batch)
        w_tilde, xi = mu.sample(rng)
        packed = _packed(mu)
        out[label] = {"eq5": _time(lambda: natural_cholesky_gradient(xi, packed), repeats, min_time, budget),
                      "vanilla": _time(lambda: mu.grad_log_prob(w_tilde, xi), repeats, min_time, budget)}
    return out


def bench_eq3_single(n: int, repeats: int, min_time: float, budget: float, seed: int) -> dict:
    """eq. (3) for one trial (K = 1) only, for n beyond the main grid (its batched form needs K·d² memory)."""
    rng = np.random.default_rng(seed + n)
    d = theta_dim(n)
    mu = _distribution(rng, n, 1)
    w_tilde, xi = mu.sample(rng)
    g = flatten_cholesky(*mu.grad_log_prob(w_tilde, xi))
    learner = _npgu(1, d, 50, rng)
    t = float(learner.steps[0] + 1)
    fisher = learner.fisher
    updated = _direct_update(fisher, g, t)
    return {"n": n, "d": d, "K": 1, "single": {
        "eq3": _time(lambda: learner.precondition(g), repeats, min_time, budget),
        "eq3_update": _time(lambda: _direct_update(fisher, g, t), repeats, min_time, budget),
        "eq3_solve": _time(lambda: np.linalg.solve(updated, g[:, :, None]), repeats, min_time, budget)}}


def fit_slope(ns, times) -> float:
    """Least-squares slope of log t against log n."""
    return float(np.polyfit(np.log(ns), np.log(times), 1)[0])


def summarize(rows: list[dict], fit_from: int) -> dict:
    fit_rows = [r for r in rows if r["n"] >= fit_from]
    fit_ns = [r["n"] for r in fit_rows]
    slopes = {}
    for label in ("single", "batched"):
        slopes[label] = {}
        for name in SERIES:
            if len(fit_rows) >= 2:
                slopes[label][name] = fit_slope(fit_ns, [r[label][name]["median_s"] for r in fit_rows])
                slopes[label][name + "_vs_d"] = float(np.polyfit(
                    np.log([r["d"] for r in fit_rows]), np.log([r[label][name]["median_s"] for r in fit_rows]), 1)[0])
    # slope between successive n: shows where the asymptotic power sets in
    local = {label: {name: [fit_slope([a["n"], b["n"]], [a[label][name]["median_s"], b[label][name]["median_s"]])
                            for a, b in zip(rows[:-1], rows[1:])] for name in SERIES}
             for label in ("single", "batched")}
    slopes_min = {label: {name: fit_slope(fit_ns, [r[label][name]["min_s"] for r in fit_rows]) for name in SERIES}
                  for label in ("single", "batched")} if len(fit_rows) >= 2 else {}
    return {"fit_n": fit_ns, "slopes_log_t_vs_log_n": slopes, "slopes_of_min_times": slopes_min,
            "local_slopes_n_pairs": [[a["n"], b["n"]] for a, b in zip(rows[:-1], rows[1:])],
            "local_slopes": local}


def _extended(rows: list[dict], extra: list[dict], fit_from: int, eq3_extra: list[dict] = ()) -> dict:
    """Slopes over n ≥ fit_from including the larger extra n: eq. (5) / vanilla, and eq. (3) for one trial."""
    out = {}
    extended = [r for r in rows if r["n"] >= fit_from] + list(extra)
    if extra and len(extended) >= 2:
        out["eq5_extended_fit_n"] = [r["n"] for r in extended]
        out["eq5_extended_slopes"] = {
            label: {name: fit_slope([r["n"] for r in extended], [r[label][name]["median_s"] for r in extended])
                    for name in ("eq5", "vanilla")} for label in ("single", "batched")}
    extended = [r for r in rows if r["n"] >= fit_from] + list(eq3_extra)
    if eq3_extra and len(extended) >= 2:
        out["eq3_extended_fit_n"] = [r["n"] for r in extended]
        out["eq3_extended_slopes_single"] = {
            name: fit_slope([r["n"] for r in extended], [r["single"][name]["median_s"] for r in extended])
            for name in ("eq3", "eq3_update", "eq3_solve")}
        last = sorted(rows + list(eq3_extra), key=lambda r: r["n"])[-2:]
        out["eq3_last_pair_slopes_single"] = {
            "n": [r["n"] for r in last],
            **{name: fit_slope([r["n"] for r in last], [r["single"][name]["median_s"] for r in last])
               for name in ("eq3", "eq3_update", "eq3_solve")}}
    return out


def _replot(args) -> dict:
    result = json.loads(args.from_json.read_text())
    rows, extra = result["rows"], result.get("eq5_extra_rows", [])
    eq3_extra = result.get("eq3_extra_rows", [])
    for key in [k for k in result if k.startswith(("slopes", "local_slopes", "eq5_extended", "eq3_extended",
                                                    "eq3_last", "fit_n"))]:
        del result[key]
    summary = summarize(rows, args.fit_from)
    summary.update(_extended(rows, extra, args.fit_from, eq3_extra))
    result.update(summary, fit_from=args.fit_from)
    args.out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out_json, result)
    plot(rows, summary, result["K"], args.out_png, extra, eq3_extra)
    _report(rows, summary)
    return result


def _report(rows: list[dict], summary: dict) -> None:
    print(table(rows))
    print(f"slopes of log t vs log n over n = {summary['fit_n']}:")
    for label, slopes in summary["slopes_log_t_vs_log_n"].items():
        print(f"  {label}: " + ", ".join(f"{k} {v:.2f}" for k, v in slopes.items() if not k.endswith("_vs_d")))
    print("local slopes between successive n " + str(summary["local_slopes_n_pairs"]) + ":")
    for label, slopes in summary["local_slopes"].items():
        for name, values in slopes.items():
            print(f"  {label} {name}: " + " ".join(f"{v:.2f}" for v in values))
    if "eq5_extended_slopes" in summary:
        print(f"eq5 / vanilla slopes over n = {summary['eq5_extended_fit_n']}: {summary['eq5_extended_slopes']}")
    if "eq3_extended_slopes_single" in summary:
        print(f"eq3 single slopes over n = {summary['eq3_extended_fit_n']}: {summary['eq3_extended_slopes_single']}; "
              f"last pair {summary['eq3_last_pair_slopes_single']}")


def table(rows: list[dict]) -> str:
    head = ("| n | d | eq5 µs | vanilla µs | eq3 (upd+solve) µs | eq3 / eq5 | "
            "eq5 K=100 µs/call | eq3 K=100 µs/call | eq3/eq5 K=100 |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        s, b = r["single"], r["batched"]
        lines.append(
            f"| {r['n']} | {r['d']} | {1e6 * s['eq5']['median_s']:.1f} | {1e6 * s['vanilla']['median_s']:.1f} | "
            f"{1e6 * s['eq3']['median_s']:.1f} | {s['eq3']['median_s'] / s['eq5']['median_s']:.1f} | "
            f"{1e6 * b['eq5']['median_s']:.1f} | {1e6 * b['eq3']['median_s']:.0f} | "
            f"{b['eq3']['median_s'] / b['eq5']['median_s']:.1f} |")
    return "\n".join(lines)


def plot(rows: list[dict], summary: dict, k: int, path: Path, extra: list[dict] = (),
         eq3_extra: list[dict] = ()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = np.array([r["n"] for r in rows], dtype=float)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=False)
    styles = {"eq5": ("C0", "o-"), "vanilla": ("C2", "s--"), "eq3": ("C3", "^-"),
              "eq3_update": ("C1", "v:"), "eq3_solve": ("C4", "d:")}
    fit_n = summary["fit_n"]
    for ax, label, title in ((axes[0], "single", "one sample (K = 1)"),
                             (axes[1], "batched", f"batched, K = {k} trials per call")):
        for name in SERIES:
            color, style = styles[name]
            times = np.array([r[label][name]["median_s"] for r in rows])
            slope = summary["slopes_log_t_vs_log_n"][label].get(name)
            tag = f" (slope {slope:.2f})" if slope is not None else ""
            ax.loglog(ns, times, style, color=color, label=LABELS[name] + tag, ms=4)
            if extra and name in ("eq5", "vanilla"):
                ax.loglog([r["n"] for r in extra], [r[label][name]["median_s"] for r in extra], style,
                          color=color, mfc="none", ms=4, alpha=0.6)
            if eq3_extra and label == "single" and name.startswith("eq3"):
                ax.loglog([r["n"] for r in eq3_extra], [r[label][name]["median_s"] for r in eq3_extra], style,
                          color=color, mfc="none", ms=4, alpha=0.6)
        # reference slopes n³ and n⁶, anchored at the largest n of eq. (5) and eq. (3)
        last = rows[-1][label]
        guide = np.array([fit_n[0] if fit_n else ns[0], ns[-1]])
        ax.loglog(guide, last["eq5"]["median_s"] * (guide / ns[-1]) ** 3, color="0.5", lw=0.8, label="∝ n³")
        ax.loglog(guide, last["eq3"]["median_s"] * (guide / ns[-1]) ** 6, color="0.2", lw=0.8, label="∝ n⁶")
        if fit_n:
            ax.axvspan(fit_n[0], fit_n[-1], color="0.93", zorder=0)
        ax.set_xlabel("n (controller parameters); d = n(n+3)/2")
        ax.set_ylabel("median seconds per call")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"Natural eligibility: eq. (5) vs eq. (3); slopes fitted over n = {fit_n} (shaded); "
                 "open markers: larger n, eq. (5) / vanilla (both panels) and eq. (3) (K = 1 only)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--batch", type=int, default=100, help="K for the batched timings")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--min-time", type=float, default=0.2, help="seconds per timeit loop")
    parser.add_argument("--budget", type=float, default=6.0, help="seconds per timed function (caps repeats; ≥ 3)")
    parser.add_argument("--fit-from", type=int, default=8, help="fit slopes over n ≥ this")
    parser.add_argument("--eq5-extra", type=int, nargs="*", default=[45, 64, 90, 128],
                        help="larger n at which only eq. (5) and the vanilla eligibility are timed")
    parser.add_argument("--eq3-extra", type=int, nargs="*", default=[45, 64],
                        help="larger n at which eq. (3) is timed for one trial only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from-json", type=Path, default=None,
                        help="re-summarize and re-plot the timings of an earlier output (no timing)")
    parser.add_argument("--out-json", type=Path, default=ROOT / "docs/results/natural_gradient_cost.json")
    parser.add_argument("--out-png", type=Path, default=ROOT / "docs/figures/natural_gradient_cost.png")
    args = parser.parse_args(argv)

    if args.from_json is not None:
        return _replot(args)
    started = time.perf_counter()
    rows = []
    for n in sorted(args.sizes):
        rows.append(bench_size(n, args.batch, args.repeats, args.min_time, args.budget, args.seed))
        r = rows[-1]
        print(f"n={n:3d} d={r['d']:4d}  eq5 {1e6 * r['single']['eq5']['median_s']:9.1f} µs  "
              f"eq3 {1e6 * r['single']['eq3']['median_s']:10.1f} µs  | K={args.batch}: "
              f"eq5 {1e6 * r['batched']['eq5']['median_s']:10.1f} µs  eq3 {1e6 * r['batched']['eq3']['median_s']:12.1f} µs",
              flush=True)
    summary = summarize(rows, args.fit_from)
    extra = []
    for n in sorted(args.eq5_extra):
        extra.append(bench_eq5_only(n, args.batch, args.repeats, args.min_time, args.budget, args.seed))
        print(f"n={n:3d} (eq5 only)  eq5 {1e6 * extra[-1]['single']['eq5']['median_s']:9.1f} µs  | K={args.batch}: "
              f"eq5 {1e6 * extra[-1]['batched']['eq5']['median_s']:10.1f} µs", flush=True)
    eq3_extra = []
    for n in sorted(args.eq3_extra):
        eq3_extra.append(bench_eq3_single(n, args.repeats, args.min_time, args.budget, args.seed))
        print(f"n={n:3d} (eq3 single only)  eq3 {1e6 * eq3_extra[-1]['single']['eq3']['median_s']:12.1f} µs", flush=True)
    summary.update(_extended(rows, extra, args.fit_from, eq3_extra))
    wall = time.perf_counter() - started
    result = {
        "description": "median seconds per call; eq5 = natural_cholesky_gradient (ξ and C packed as in θ given); "
                       "vanilla = CholeskyGaussian.grad_log_prob; eq3 = NPGU.precondition (the library's eq. (3) "
                       "rank-one FIM update over d = n(n+3)/2 plus numpy.linalg.solve), g given; eq3_update / "
                       "eq3_solve = the two halves written directly in numpy. 'single': arrays of batch 1; "
                       "'batched': K trials per call (time per call, not per trial).",
        "ridge": RIDGE, "K": args.batch, "sizes": sorted(args.sizes), "fit_from": args.fit_from,
        "blas_threads": {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")},
        "numpy": np.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "wall_seconds": wall, **summary, "rows": rows, "eq5_extra_rows": extra,
        "eq3_extra_rows": eq3_extra,
    }
    args.out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out_json, result)
    plot(rows, summary, args.batch, args.out_png, extra, eq3_extra)
    _report(rows, summary)
    print(f"wall {wall:.1f} s; wrote {args.out_json} and {args.out_png}")
    return result


if __name__ == "__main__":
    main()
