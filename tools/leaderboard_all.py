"""The whole leaderboard, tuning included, as one resumable command (docs/LEADERBOARD.md, "Regenerating").

    python tools/leaderboard_all.py --out runs/board [--tasks crawler,crawler3,lqr] [--runs 20] [--split-runs 50]
        [--sb3-runs 20] [--sac-runs 20] [--sac-budgets 20000] [--no-sb3] [--num-cpus N] [--address HOST:PORT]
        [--budgets 20000,100000] [--methods all] [--doc docs/LEADERBOARD.md] [--dry-run]

Runs, in two lanes side by side, the commands that docs/LEADERBOARD.md gives one by one; each resumes by
itself (a finished cell is read back, never rerun), so this command, started again, goes on where it stopped:

- lane 1, ``npgpe bench`` on Ray (``--num-cpus``, default all cores but the one lane 2 takes; or a cluster,
  ``--address``): the 20 000-step tuning (the 3 × 3 grids and two extension rounds), the 100 000-step
  tuning (the reduced grid around the 20 000-step choices), then the held-out bench at each budget with
  its own table (``--runs`` runs, ``--split-runs`` where a cell's runs split);
- lane 2, tools/sb3_baselines.py, one process (PPO and SAC, one torch thread each): PPO's nine-rate tuning
  at 20 000 steps, SAC's reduced three-rate tuning there, each tuned again around its choice at 100 000
  steps, and their held-out cells (``--sb3-runs`` / ``--sac-runs``, and ``--split-runs`` where a cell's runs
  split, as in lane 1);
- then ``npgpe bench --report`` over every bench directory, into ``--doc``.

``--dry-run`` prints the commands and runs nothing; ``--times`` prints what each stage has cost so far (its
finished cells' wall and CPU seconds, read from their result.json) and runs nothing. Bad input is one line and exit 2; an interrupt stops
the lane's command (the finished cells are kept) and exits 130.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUDGETS = "20000,100000"  # the first tuned on the full grid, each later one on the reduced grid around it
TUNING_RUNS = 4  # trials per tuning point, every method


def lanes(args) -> tuple[list[tuple[str, list[str]]], list[tuple[str, list[str]]], list[str]]:
    """(lane 1's stages, lane 2's stages, the report's command): each stage (name, argv)."""
    out, tasks_, budgets = args.out, args.tasks, args.budgets
    npgpe = [args.python, "-m", "npgpe.cli", "bench"]
    where = (["--address", args.address] if args.address else []) + \
        (["--num-cpus", str(args.num_cpus)] if args.num_cpus else []) + ["--quiet"]
    first = budgets[0]
    lane1 = [(f"tune{b}", [*npgpe, "--tune", "--tasks", tasks_, "--methods", args.methods, "--budget", str(b),
                           "--seeds", str(TUNING_RUNS),
                           *([] if b == first else ["--hparams", str(out / f"tune{first}" / "hparams.json")]),
                           "--out", str(out / f"tune{b}"), *where]) for b in budgets]
    lane1 += [(f"bench{b}", [*npgpe, "--tasks", tasks_, "--methods", args.methods, "--budget", str(b), "--seeds",
                             str(args.runs), "--split-runs", str(args.split_runs), "--hparams",
                             str(out / f"tune{b}" / "hparams.json"), "--out", str(out / f"bench{b}"), *where])
              for b in budgets]
    lane2: list[tuple[str, list[str]]] = []
    benches = [out / f"bench{b}" for b in budgets]
    if not args.no_sb3:
        sb3 = [args.python, str(ROOT / "tools" / "sb3_baselines.py"), "--tasks", *tasks_.split(","),
               *(["--hparams", *args.sb3_hparams] if args.sb3_hparams else [])]
        for algo, runs, reduced, its_budgets in (("ppo", args.sb3_runs, [], budgets),
                                                 ("sac", args.sac_runs, ["--reduced"], args.sac_budgets)):
            for b in its_budgets:
                grid = reduced if b == first else ["--around", str(out / f"{algo}-tune{first}" / "hparams.json")]
                lane2.append((f"{algo}-tune{b}", [*sb3, "--algos", algo, "--steps", str(b), "--runs",
                                                  str(TUNING_RUNS), "--tune", str(out / f"{algo}-tune{b}"), *grid]))
            for b in its_budgets:
                lane2.append((f"{algo}-bench{b}", [*sb3, "--algos", algo, "--steps", str(b), "--runs", str(runs),
                                                   "--split-runs", str(split_runs(args, runs)), "--bench", str(out / f"{algo}-bench{b}"), "--tuned",
                                                   str(out / f"{algo}-tune{b}" / "hparams.json")]))
                benches.append(out / f"{algo}-bench{b}")
    report = [*npgpe, "--report", *map(str, benches), "--doc", str(args.doc), *label(args)]
    return lane1, lane2, report


def stage_times(out: Path, stages: list[tuple[str, list[str]]]) -> list[str]:
    """A markdown table of what each stage has cost so far: its finished cells, the sum of their wall
    seconds (each cell runs on one core: core-seconds, inflated where the cores were shared), the sum of
    their CPU seconds (learner and physics; the cells that measure it), and the runs kept by its
    unfinished SB3 cells."""
    lines = ["| stage | cells done | wall s, summed over cells | CPU s (cells measured) | runs kept, unfinished cells |",
             "|---|---|---|---|---|"]
    for name, _ in stages:
        cells = out / name / "cells"
        wall = cpu = 0.0
        done = measured = 0
        for path in sorted(cells.glob("*/result.json")):
            try:
                result = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            done += 1
            wall += float(result.get("wall_seconds") or 0.0)
            if result.get("train_cpu_seconds") is not None:
                cpu, measured = cpu + float(result["train_cpu_seconds"]), measured + 1
        kept = sum(1 for path in cells.glob("*/run-*.json") if not (path.parent / "result.json").exists())
        lines.append(f"| {name} | {done} | {wall:.0f} | " + (f"{cpu:.0f} ({measured})" if measured else "–")
                     + f" | {kept or ''} |")
    return lines


def split_runs(args, runs: int) -> int:
    """The runs of a cell whose ``runs`` runs split: ``--split-runs`` in proportion, as ``--runs`` grows to it
    (20 → 50: SAC's reduced 5 → 13)."""
    return max(runs + 1, math.ceil(runs * args.split_runs / args.runs))


def label(args) -> list[str]:
    """The report's --label: where PPO's and SAC's rows follow a reduced protocol, and how."""
    notes = []
    if args.no_sb3:
        notes.append("PPO and SAC not run")
    else:
        if args.sb3_runs != args.runs:
            notes.append(f"PPO: {args.sb3_runs} held-out runs ({split_runs(args, args.sb3_runs)} where they split)")
        missing = [str(b) for b in args.budgets if b not in args.sac_budgets]
        notes.append("SAC: its learning rate tuned on 3 points (--reduced) at " f"{args.sac_budgets[0]} steps"
                     + (f", {args.sac_runs} held-out runs ({split_runs(args, args.sac_runs)} where they split)"
                        if args.sac_runs != args.runs else "")
                     + (f", not run at {', '.join(missing)} steps (cost)" if missing else ""))
    return ["--label", "Reduced protocol rows: " + "; ".join(notes)]


#: Held while a stage starts and while _stop reads the running stages, so that no stage starts unseen by a stop.
STARTING = threading.Lock()
STOPPING = threading.Event()


def run_lane(stages: list[tuple[str, list[str]]], status: dict, key: str, running: dict) -> None:
    """Run ``stages`` in order; ``status[key]`` ends as None (all done) or the first failing stage's
    (name, return code); ``running[key]`` is the stage's process while it runs."""
    for name, argv in stages:
        with STARTING:
            if STOPPING.is_set():
                status[key] = (name, 130)
                return
            print(f"leaderboard_all: {key}: {name}: {shlex.join(argv)}", file=sys.stderr, flush=True)
            # a session of its own: an interrupt reaches it once, forwarded by _stop, not twice from the terminal
            running[key] = process = subprocess.Popen(argv, cwd=ROOT, start_new_session=True)
        code = process.wait()
        if code != 0:
            status[key] = (name, code)
            print(f"leaderboard_all: {key} stopped at {name} (exit {code}); the other lane goes on", file=sys.stderr,
                  flush=True)
            return
    status[key] = None


def _stop(running: dict) -> None:
    """Stop the lanes' running commands as Ctrl-C would (each keeps its finished cells), then wait; no
    stage starts after it."""
    with STARTING:
        STOPPING.set()
        live = [p for p in running.values() if p.poll() is None]
    for process in live:
        process.send_signal(signal.SIGINT)
    for process in live:
        try:
            process.wait(timeout=120)
        except subprocess.TimeoutExpired:
            process.kill()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="one directory for every stage's output")
    parser.add_argument("--tasks", default="crawler,crawler3,lqr")
    parser.add_argument("--methods", default="all", help="npgpe bench's methods (all: every registered learner)")
    parser.add_argument("--budgets", default=BUDGETS, help="agent steps per run, comma-separated: the first tuned "
                                                           "on the full grid, each other around its choices")
    parser.add_argument("--sb3-hparams", nargs="+", default=[], metavar="KEY=VALUE", help=argparse.SUPPRESS)
    parser.add_argument("--runs", type=int, default=20, help="held-out runs per method, task and budget")
    parser.add_argument("--split-runs", type=int, default=50, help="runs where a cell's runs split")
    parser.add_argument("--sb3-runs", type=int, default=20, help="PPO's held-out runs per task and budget")
    parser.add_argument("--sac-runs", type=int, default=20, help="SAC's held-out runs per task and budget")
    parser.add_argument("--sac-budgets", default=None, help="SAC's budgets, a part of --budgets that starts with its "
                                                            "first (default: all; SAC costs ~30 ms per agent step)")
    parser.add_argument("--no-sb3", action="store_true", help="leave PPO and SAC out (no torch needed)")
    parser.add_argument("--num-cpus", type=int, default=None, help="lane 1's local Ray CPUs (default: all cores "
                                                                   "but one while lane 2 runs)")
    parser.add_argument("--address", default=None, help="lane 1 on this Ray cluster (auto or HOST:PORT)")
    parser.add_argument("--doc", type=Path, default=ROOT / "docs" / "LEADERBOARD.md")
    parser.add_argument("--python", default=sys.executable, help=argparse.SUPPRESS)
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    parser.add_argument("--times", action="store_true", help="print each stage's cost so far, run nothing")
    args = parser.parse_args(argv)
    args.out, args.doc = args.out.resolve(), args.doc.resolve()  # the stages run from the project's root
    for flag in ("runs", "split_runs", "sb3_runs", "sac_runs"):
        if getattr(args, flag) < 1:
            parser.exit(2, f"error: --{flag.replace('_', '-')} must be a positive integer, got {getattr(args, flag)}\n")
    try:
        args.budgets = [int(b) for b in str(args.budgets).split(",")]
    except ValueError:
        args.budgets = []
    if not args.budgets or min(args.budgets) < 1 or len(set(args.budgets)) != len(args.budgets):
        parser.exit(2, f"error: --budgets expects distinct positive integers, e.g. 20000,100000\n")
    try:
        args.sac_budgets = args.budgets if args.sac_budgets is None else [int(b) for b in args.sac_budgets.split(",")]
    except ValueError:
        args.sac_budgets = []
    if not args.sac_budgets or args.sac_budgets[0] != args.budgets[0] or not set(args.sac_budgets) <= set(args.budgets):
        parser.exit(2, "error: --sac-budgets must be some of --budgets, starting with its first (where SAC is "
                       "tuned on its own grid)\n")
    if args.split_runs <= args.runs:
        parser.exit(2, f"error: --split-runs ({args.split_runs}) must be above --runs ({args.runs})\n")
    if args.num_cpus is not None and args.num_cpus < 1:
        parser.exit(2, f"error: --num-cpus must be a positive integer, got {args.num_cpus}\n")
    import tasks
    from npgpe.experiments import bench, sweep

    try:
        sweep.parse_names(args.tasks, "--tasks", list(tasks.names()))
        bench.parse_methods(args.methods)
    except ValueError as error:
        parser.exit(2, f"error: {error}\n")
    if not args.no_sb3:
        import importlib.util

        if importlib.util.find_spec("stable_baselines3") is None and not (args.dry_run or args.times):
            parser.exit(2, 'error: PPO and SAC need Stable-Baselines3 (pip install -e ".[baselines]"); or --no-sb3\n')
        if args.num_cpus is None and args.address is None:
            args.num_cpus = max(1, (os.cpu_count() or 2) - 1)
    lane1, lane2, report = lanes(args)
    if args.times:
        print("\n".join(stage_times(args.out, [*lane1, *lane2])))
        return 0
    if args.dry_run:
        for name, command in [*lane1, *lane2, ("report", report)]:
            print(f"{name}: {shlex.join(command)}")
        return 0
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.exit(2, f"error: cannot write --out {args.out}: {error.strerror or error}\n")
    status: dict = {}
    running: dict = {}
    threads = [threading.Thread(target=run_lane, args=(stages, status, key, running), daemon=True)
               for key, stages in (("lane 1", lane1), ("lane 2", lane2)) if stages]
    # SIGINT and SIGTERM as Ctrl-C, even where SIGINT came ignored (a background job of a script): the stages
    # then start with SIGINT at its default, so that _stop's SIGINT reaches them
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            while thread.is_alive():
                thread.join(timeout=1.0)
    except KeyboardInterrupt:
        _stop(running)
        print("leaderboard_all: interrupted; the finished cells are kept, the same command goes on", file=sys.stderr)
        return 130
    failed = {k: v for k, v in status.items() if v is not None}
    if failed:
        print("leaderboard_all: " + "; ".join(f"{k} stopped at {name} (exit {code})" for k, (name, code)
                                              in failed.items()) + "; the same command goes on from there",
              file=sys.stderr)
        return 1
    print(f"leaderboard_all: report: {shlex.join(report)}", file=sys.stderr, flush=True)
    return subprocess.run(report, cwd=ROOT).returncode


if __name__ == "__main__":
    sys.exit(main())
