"""``npgpe bench``: the leaderboard's cells through the sweep, its tuning (``--tune``) and its report
(``--report DIR``)."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

from npgpe.cli.common import EXIT_WRITE_FAILED, UsageError, integer_at_least, non_negative_int, positive_int


def add_parser(commands) -> None:
    parser = commands.add_parser("bench", help="the leaderboard: every method on every task at equal budgets, held-out "
                                              "seeds (through the sweep); --report DIR writes its statistics")
    parser.add_argument("--tasks", help="task names, comma-separated")
    parser.add_argument("--methods", help="learner names, comma-separated, or all (every registered learner but "
                                         "aliases and study variants)")
    parser.add_argument("--budget", help="agent steps per run, comma-separated (e.g. 20000,100000)")
    parser.add_argument("--seeds", type=positive_int, help="runs per method, task and budget (held-out seeds)")
    parser.add_argument("--out", type=Path, help="bench directory (results.csv, cells/)")
    parser.add_argument("--split-runs", type=positive_int, metavar="N",
                       help="then run N runs (more than --seeds) of each cell whose runs split: at least 10 %% of "
                            "them end stuck and at least 10 %% do not (docs/LEADERBOARD.md)")
    parser.add_argument("--hparams", type=Path, metavar="FILE.json",
                       help="the tuned hyper-parameter table (default docs/results/leaderboard_hparams.json); "
                            "with --tune: tune the step alone around its choices (the reduced grid)")
    parser.add_argument("--address", metavar="auto|HOST:PORT", help="join this Ray cluster (default: a local Ray)")
    parser.add_argument("--num-cpus", type=positive_int, default=None, help="CPUs of the local Ray")
    parser.add_argument("--retries", type=non_negative_int, default=2)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--tune", action="store_true",
                       help="run the equal-budget tuning instead (nine grid points per method, --seeds trials each on "
                            "the tuning seed, one --budget) and write the chosen table to OUT/hparams.json")
    parser.add_argument("--report", type=Path, nargs="+", metavar="DIR",
                       help="write the report of the bench in DIR instead (several DIRs: read as one bench)")
    parser.add_argument("--doc", type=Path, help="with --report: the markdown file (default docs/LEADERBOARD.md)")
    parser.add_argument("--figures", type=Path, help="with --report: figure folder (default figures/leaderboard "
                                                   "beside the doc)")
    parser.add_argument("--reps", type=integer_at_least(10, "≥ 10"), default=2000, help="bootstrap replications")
    parser.add_argument("--label", default="", help="with --report: a line shown above the results")


def _report(args) -> int:
    """``--report``: the leaderboard of finished benches, into ``--doc`` and ``--figures``."""
    from npgpe.experiments import leaderboard

    try:
        written = leaderboard.report(args.report, doc=args.doc, figures=args.figures, reps=args.reps,
                                     label=args.label)
    except ValueError as error:
        raise UsageError(f"bench: {error}") from None
    except OSError as error:
        print(f"error: bench: cannot write {error.filename}: {error.strerror or error}", file=sys.stderr)
        return EXIT_WRITE_FAILED
    print(f"bench: report in {written['doc']}, {len(written['figures'])} figures", file=sys.stderr)
    return 0


def run(args) -> int:
    import signal

    from npgpe.experiments import bench

    run_flags = [flag for flag, value in (("--tasks", args.tasks), ("--methods", args.methods),
                                          ("--budget", args.budget), ("--seeds", args.seeds), ("--out", args.out),
                                          ("--hparams", args.hparams), ("--address", args.address),
                                          ("--num-cpus", args.num_cpus), ("--split-runs", args.split_runs))
                 if value is not None]
    if args.report is not None:
        if run_flags or args.tune:
            raise UsageError(f"bench: --report reads a finished bench; drop {', '.join(run_flags or ['--tune'])}")
        return _report(args)
    report_flags = [flag for flag, value in (("--doc", args.doc), ("--figures", args.figures),
                                             ("--label", args.label or None)) if value is not None]
    if report_flags:
        raise UsageError(f"bench: {', '.join(report_flags)} go with --report")
    missing = [flag for flag, value in (("--tasks", args.tasks), ("--methods", args.methods),
                                        ("--budget", args.budget), ("--seeds", args.seeds), ("--out", args.out))
               if value is None]
    if missing:
        raise UsageError(f"bench: {', '.join(missing)} required (or --report DIR)")
    if args.tune and args.split_runs is not None:
        raise UsageError("bench: --split-runs goes with the held-out bench, not with --tune")
    try:
        run = (functools.partial(bench.tune, around=args.hparams) if args.tune
               else functools.partial(bench.run_bench, hparams_file=args.hparams, split_runs=args.split_runs))
        report = run(args.tasks, args.methods, args.budget, args.seeds, args.out, address=args.address,
                     num_cpus=args.num_cpus, retries=args.retries, progress=not args.quiet and sys.stderr.isatty())
    except ValueError as error:
        raise UsageError(f"bench: {error}") from None
    except OSError as error:
        print(f"error: bench: cannot write {error.filename or args.out}: {error.strerror or error}; the cells written "
              f"before are intact, the same command runs the rest", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except KeyboardInterrupt as stop:
        print(f"bench: interrupted; the finished cells are in {args.out}, the same command runs the rest",
              file=sys.stderr)
        return 128 + getattr(stop, "signum", signal.SIGINT)
    from npgpe.experiments import sweep

    if "table" in report:
        print(bench.format_choice(report["table"]))
        print(f"bench: the chosen hyper-parameters are in {args.out / bench.TUNE_FILE} (pass it as --hparams)",
              file=sys.stderr)
    if report.get("untuned"):
        print(f"bench: note: {args.hparams or bench.DEFAULT_HPARAMS} has no tuned hyper-parameters for "
              f"{', '.join(report['untuned'])}: those cells ran the registered defaults (tune them with --tune, then "
              "pass its hparams.json as --hparams); the report says so", file=sys.stderr)
    print(sweep.final_line(report).replace("sweep:", "bench:", 1), file=sys.stderr)
    return 1 if report["failed"] else 0

