"""The cost ladder: one agent step of every learner against the physics step of its task, from the
crawler's 6 controller weights to Humanoid's 5 916 (the rungs of the MuJoCo suite).

Per cell (task, learner, K trials), timed in one process on one core:

    learner    ψ and the learner's step, physics excluded: ``Policy.act(s)`` then ``Policy.learn(r)``
               on random states s ~ N(0, I) and rewards r ~ N(0, 10⁻⁶) (small, so that the vanilla
               gradients do not run off to non-finite traces within the timing; the arithmetic per
               step does not depend on r's size), the learner's update included; episodic methods in
               their horizon form (each candidate held H agent steps), timed over whole generations
               of P·H steps from a generation's start, so that each generation's update is amortised
               over its steps: the same work per step as P episodes of H steps
    physics    the task's batched trials, ``observe()`` then ``step(u)``, for the same K
    memory     the bytes of the learner's state (``state_dict()``) per trial

Seconds per agent step of all K trials: total time over at least ``--min-time`` seconds of steps
(3 at least; one step when a single step takes longer than ``--max-step``; whole generations for
the episodic methods, after one untimed generation). A cell whose state
would exceed ``--max-bytes`` is not built and is reported as such. Writes the rows to ``--out-json``
as they are measured (resumable: rows already there are kept) and a log-log plot of seconds per
step against n with the fitted slopes to ``--out-png``.

    python tools/bench_cost_ladder.py --out-json docs/results/cost_ladder.json --out-png docs/figures/cost_ladder.png
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: the numbers measure the algorithm, not the idle cores

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import npgpe  # noqa: E402, F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import numpy as np  # noqa: E402

from npgpe.algorithms import compiled as kernels  # noqa: E402
from npgpe.algorithms import learner_names  # noqa: E402
from npgpe.cli.common import Parser, UsageError  # noqa: E402
from npgpe.training import Plan, Policy, RunConfig, write_json  # noqa: E402
from npgpe.training.cost_model import model_from_ladder  # noqa: E402

RUNGS = ("crawler", "crawler3", "swimmer", "hopper", "halfcheetah", "walker2d", "ant", "humanoid")
#: One core's time for the largest-n question: 1 M agent steps of one trial within 6 h.
BUDGET_STEPS, BUDGET_SECONDS = 1_000_000, 6 * 3600.0


def _plan(task: str, learner: str, trials: int) -> Plan:
    return Plan.resolve(RunConfig(task=task, learner=learner, steps=BUDGET_STEPS, trials=trials, seed=0, workers=1))


def _timed(step, min_time: float, max_step: float, period: int = 1) -> tuple[float, int]:
    """(seconds per call, calls) of ``step`` over at least ``min_time`` seconds and 3 calls, in whole
    periods of ``period`` calls after one untimed period (a generation of an episodic method)."""
    started = time.perf_counter()
    step()
    first = time.perf_counter() - started
    if period == 1 and first > max_step:
        return first, 1
    for _ in range(period - 1):
        step()
    calls, started = 0, time.perf_counter()
    while calls < 3 or calls % period or time.perf_counter() - started < min_time:
        step()
        calls += 1
    return (time.perf_counter() - started) / calls, calls


def learner_cell(task: str, learner: str, trials: int, min_time: float, max_step: float, max_bytes: float) -> dict:
    plan = _plan(task, learner, trials)
    n = plan.controller.n_params
    one = plan.learner_class(plan.controller, [np.random.default_rng(1)], plan.hparams)
    per_trial = sum(np.asarray(v).nbytes for v in one.state_dict().values())
    row = {"task": task, "learner": learner, "trials": trials, "n": n, "state_bytes_per_trial": int(per_trial)}
    if per_trial * trials > max_bytes:
        return {**row, "skipped": f"state {per_trial * trials / 2**30:.1f} GB > --max-bytes"}
    rng = np.random.default_rng(0)
    built = plan.learner_class(plan.controller, [np.random.default_rng(k) for k in range(trials)], plan.hparams)
    policy = Policy(built, plan.controller)
    states = rng.normal(size=(64, trials, plan.controller.n_state))
    rewards = 1e-3 * rng.normal(size=(64, trials))
    t = [0]

    def step():
        policy.act(states[t[0] % 64])
        policy.learn(rewards[t[0] % 64])
        t[0] += 1

    # a generation of an episodic method: P candidates of H steps (the online learners update every step)
    period = built.population_size * built.horizon if hasattr(built, "population_size") else 1
    seconds, calls = _timed(step, min_time, max_step, period)
    return {**row, "learner_seconds_per_step": seconds, "steps_timed": calls, "steps_per_update": period}


def physics_cell(task: str, trials: int, min_time: float) -> dict:
    plan = _plan(task, "ars", trials)
    batch = plan.make_trials([np.random.default_rng(k) for k in range(trials)])
    u = np.full((trials, plan.controller.n_controls), 0.5 if task.startswith("crawler") else 0.0)

    def step():
        batch.observe()
        batch.step(u)

    seconds, calls = _timed(step, min_time, np.inf)
    return {"task": task, "trials": trials, "n": plan.controller.n_params, "physics_seconds_per_step": seconds,
            "steps_timed": calls}


def in_child(cell, args: tuple, timeout: float) -> dict:
    """``cell(*args)`` in a forked process, so that a cell that outgrows the machine (pycma's n × n
    eigendecomposition at n = 5 916, NPG(u)'s solve) is stopped after ``timeout`` seconds."""
    import multiprocessing

    context = multiprocessing.get_context("fork")
    receive, send = context.Pipe(duplex=False)

    def run():
        try:
            send.send(cell(*args))
        except Exception as error:  # noqa: BLE001 - reported as the cell's row
            send.send({"error": f"{type(error).__name__}: {error}"})

    child = context.Process(target=run, daemon=True)
    child.start()
    ready = receive.poll(timeout)
    row = receive.recv() if ready else {"skipped": f"over {timeout:.0f} s"}
    child.kill()
    child.join()
    return row


def fit(rows: list[dict], learner: str, trials: int, n_from: int) -> dict | None:
    """log t = a + p log n over the rungs with n ≥ n_from: the slope p and, where the fitted line
    crosses the 6 h budget within twice the largest rung, the n at which it does (farther out the
    line says nothing: ``None``)."""
    points = [(r["n"], r["learner_seconds_per_step"]) for r in rows
              if r.get("learner") == learner and r["trials"] == trials and "learner_seconds_per_step" in r
              and r["n"] >= n_from]
    if len({n for n, _ in points}) < 2:
        return None
    x, y = np.log([p[0] for p in points]), np.log([p[1] for p in points])
    slope, intercept = np.polyfit(x, y, 1)
    crossing = float(np.exp((np.log(_limit(trials)) - intercept) / slope)) if slope > 0 else np.inf
    return {"slope": float(slope),
            "n_for_1M_steps_in_6h": crossing if crossing <= 2 * max(p[0] for p in points) else None}


def _limit(trials: int) -> float:
    """Seconds per step of all K trials at which 1 M agent steps in all (1 M / K per trial) take 6 h."""
    return BUDGET_SECONDS / BUDGET_STEPS * trials


def summary(rows: list[dict], n_from: int) -> dict:
    """Per learner and K: the slope, the first rung where its step costs more than the task's physics,
    and the largest rung whose 1 M agent steps (learner and physics) fit in 6 h of one core, with the
    first rung that does not and why (too slow, over the memory bound, over the cell's time, failed)."""
    physics = {(r["task"], r["trials"]): r["physics_seconds_per_step"] for r in rows if "physics_seconds_per_step" in r}
    out = {}
    for learner in sorted({r["learner"] for r in rows if "learner" in r}):
        for trials in sorted({r["trials"] for r in rows}):
            cells = sorted((r for r in rows if r.get("learner") == learner and r["trials"] == trials),
                           key=lambda r: r["n"])
            timed = [r for r in cells if "learner_seconds_per_step" in r]
            if not timed:
                continue
            above = [r["task"] for r in timed if r["learner_seconds_per_step"] > physics.get((r["task"], trials), np.inf)]
            within, beyond = None, None
            for r in cells:
                total = r.get("learner_seconds_per_step", np.inf) + physics.get((r["task"], trials), 0.0)
                if total <= _limit(trials):
                    within = r["n"]
                    continue
                why = r.get("skipped") or r.get("error") or f"{total * BUDGET_STEPS / trials / 3600:.0f} h"
                beyond = {"task": r["task"], "n": r["n"], "why": why}
                break
            out[f"{learner} K={trials}"] = {"fit": fit(rows, learner, trials, n_from),
                                            "first_rung_costlier_than_physics": above[0] if above else None,
                                            "largest_rung_within_6h": within, "first_rung_not_within_6h": beyond}
    return out


def plot(rows: list[dict], trials: int, path: Path, n_from: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    learners = sorted({r["learner"] for r in rows if "learner" in r})
    colours = plt.cm.tab20(np.linspace(0, 1, max(len(learners), 1)))
    for index, learner in enumerate(learners):
        cells = sorted((r for r in rows if r.get("learner") == learner and r["trials"] == trials
                        and "learner_seconds_per_step" in r), key=lambda r: r["n"])
        if cells:
            fitted = fit(rows, learner, trials, n_from)
            label = learner + (f" (slope {fitted['slope']:.2f})" if fitted else "")
            ax.plot([r["n"] for r in cells], [r["learner_seconds_per_step"] for r in cells], "-", label=label,
                    color=colours[index], marker="osD^vP*Xh<>p8d"[index % 14])
    physics = sorted((r for r in rows if "physics_seconds_per_step" in r and r["trials"] == trials),
                     key=lambda r: r["n"])
    ax.plot([r["n"] for r in physics], [r["physics_seconds_per_step"] for r in physics], "k--", lw=2,
            label="physics step of the task")
    ax.axhline(_limit(trials), color="grey", lw=0.8)
    ax.text(7, _limit(trials) * 1.15, "1 M agent steps in 6 h", color="grey", fontsize=8)
    ax.set(xscale="log", yscale="log", xlabel="controller weights n (the suite's rungs)",
           ylabel=f"seconds per agent step, K = {trials}", title=f"Cost ladder, one core (slopes fitted from n = {n_from})")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(RUNGS))
    parser.add_argument("--learners", default="all")
    parser.add_argument("--trials", default="1,10", help="K values, comma-separated")
    parser.add_argument("--min-time", type=float, default=0.3)
    parser.add_argument("--max-step", type=float, default=5.0, help="seconds: one step this slow is timed once")
    parser.add_argument("--max-bytes", type=float, default=4 * 2**30, help="learner state of all K trials")
    parser.add_argument("--cell-timeout", type=float, default=300.0, help="seconds a learner's cell may take")
    parser.add_argument("--fit-from", type=int, default=33, help="smallest n in the slope fits")
    parser.add_argument("--out-json", type=Path, required=True)
    parser.add_argument("--out-png", type=Path)
    parser.add_argument("--write-model", type=Path, metavar="JSON",
                        help="also write the K = 1 rows as the cost model `npgpe list --task` reads "
                             "(npgpe/training/cost_model.json)")
    parser.add_argument("--model-from", type=Path, nargs="+", metavar="LADDER",
                        help="with --write-model: build it from these ladders' rows, in order (the first "
                             "measurement of a cell wins), instead of --out-json's")
    try:
        args = parser.parse_args(argv)
        names = [t for t in args.tasks.split(",") if t]
        learners = list(learner_names(aliases=False)) if args.learners == "all" else \
            [a for a in args.learners.split(",") if a]
        trials = [int(k) for k in args.trials.split(",")]
        unknown = [a for a in learners if a not in learner_names()]
        if unknown:
            raise UsageError(f"--learners: unknown {', '.join(unknown)}")
        if any(k < 1 for k in trials) or args.min_time <= 0 or args.max_step <= 0:
            raise UsageError("--trials, --min-time and --max-step must be positive")
        if args.model_from and args.write_model is None:
            raise UsageError("--model-from builds the model that --write-model writes; give --write-model too")
        for name in names:
            _plan(name, "ars", 1)
    except (UsageError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    rows = json.loads(args.out_json.read_text())["rows"] if args.out_json.exists() else []
    done = {(r["task"], r.get("learner"), r["trials"]) for r in rows}
    for name in names:
        for K in trials:
            for learner in [None, *learners]:
                if (name, learner, K) in done:
                    continue
                row = physics_cell(name, K, args.min_time) if learner is None else \
                    in_child(learner_cell, (name, learner, K, args.min_time, args.max_step, args.max_bytes),
                             args.cell_timeout)
                row = {"task": name, "learner": learner, "trials": K, "n": _plan(name, "ars", 1).controller.n_params,
                       "compiled": kernels.available(), **row} if learner is not None else row
                rows.append(row)
                value = row.get("learner_seconds_per_step", row.get("physics_seconds_per_step"))
                print(f"{name:>11} n={row['n']:>5} K={K:>2} {learner or 'physics':>12}: "
                      + (f"{value * 1e3:10.4f} ms/step" if value is not None else
                         row.get("skipped", row.get("error", ""))), flush=True)
                write_json(args.out_json, {"rows": rows, "summary": summary(rows, args.fit_from),
                                           "command": " ".join(["python", "tools/bench_cost_ladder.py",
                                                                *(argv if argv is not None else sys.argv[1:])])})
    if args.out_png is not None:
        plot(rows, trials[0], args.out_png, args.fit_from)
    if args.write_model is not None:
        sources = [json.loads(path.read_text())["rows"] for path in args.model_from] if args.model_from else [rows]
        write_json(args.write_model, model_from_ladder([row for source in sources for row in source]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
