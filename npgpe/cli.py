"""The ``npgpe`` command line: ``train``, ``sweep``, ``bench``, ``replay`` and ``list``.

Bad input is one line on stderr and exit status 2, before anything in a run directory is
touched; a run whose parameters diverge or whose physics turns invalid stops with exit status 3
(``diverged: true`` or ``invalid_physics`` in result.json). A failed write (a full disk, a lost
permission, a removed directory) is one line naming the file and exit status 74 (EX_IOERR of
sysexits.h). SIGINT and SIGTERM during training checkpoint the current step and exit 130 / 143.
``sweep`` exits 1 when a cell failed (its row in results.csv says why), 130 / 143 on SIGINT / SIGTERM
(the finished cells kept, the same command runs the rest); ``bench`` (the leaderboard's cells through
the sweep, or ``--report DIR``) likewise.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from pathlib import Path
from typing import Any


EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_WRITE_FAILED = 74  # EX_IOERR, sysexits.h: an error while doing I/O on a file
EXIT_WORKER_DIED = 75  # EX_TEMPFAIL, sysexits.h: a worker process was killed; --resume continues the run


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise UsageError(f"{self.prog}: {message}")


def _integer_at_least(low: int, what: str):
    """An argparse type: an integer ≥ ``low``, else a one-line error naming ``what`` was expected."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low:
            raise argparse.ArgumentTypeError(f"expected a {what} integer, got {text!r}")
        return value
    return parse


_positive_int = _integer_at_least(1, "positive")
_non_negative_int = _integer_at_least(0, "non-negative")


def _trial_list(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated trial indices, got {text!r}") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated trial indices ≥ 0, got {text!r}")
    return values


def _setting(text: str) -> tuple[str, Any]:
    from npgpe.sweep import parse_value

    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, parse_value(raw, key)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def build_parser() -> argparse.ArgumentParser:
    import tasks
    from npgpe.learners import learner_names

    parser = _Parser(prog="npgpe", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    train = commands.add_parser("train", help="train K trials of a learner on a task (headless)")
    train.add_argument("--task", required=True, choices=tasks.names())
    train.add_argument("--agent", required=True, choices=learner_names())
    train.add_argument("--steps", required=True, type=_positive_int, help="agent steps per trial")
    train.add_argument("--trials", type=_positive_int, default=1, help="independent trials K (default 1)")
    train.add_argument("--seed", type=_non_negative_int, default=0)
    train.add_argument("--out", type=Path, help="run directory (default runs/TASK-AGENT-seedS)")
    train.add_argument("--set", dest="settings", type=_setting, action="append", default=[], metavar="KEY=VALUE",
                       help="a learner hyper-parameter or task option (see `npgpe list`); repeatable")
    train.add_argument("--record", action="store_true", help="write run.rrd for the rerun viewer")
    train.add_argument("--record-trials", type=_trial_list, default=[0], metavar="0,1")
    train.add_argument("--record-every", type=_positive_int, default=1, metavar="M")
    train.add_argument("--checkpoint-every", type=_non_negative_int, default=0, metavar="C")
    train.add_argument("--resume", action="store_true", help="continue the killed run in --out")
    train.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    train.add_argument("--workers", type=_positive_int, default=None,
                       help="processes (default: the number of cores; with --resume, the stored run's)")
    train.add_argument("--window", type=_non_negative_int, default=0,
                       help="steps per learning-curve point (default steps/100)")
    train.add_argument("--greedy-steps", type=_non_negative_int, default=None,
                       help="steps of the final greedy evaluation (default: the task's; 0: none)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")

    sweep = commands.add_parser("sweep", help="train every cell of a grid over agents, settings, tasks and "
                                              "seeds on Ray (this machine's cores, or a cluster)")
    sweep.add_argument("--config", type=Path, metavar="FILE.toml", help="the sweep from a TOML file instead of flags")
    sweep.add_argument("--task", help="task names, comma-separated")
    sweep.add_argument("--agent", help="learner names, comma-separated")
    sweep.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                       help="values of a hyper-parameter or task option, one cell each; repeatable")
    sweep.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                       help="a hyper-parameter or task option for every cell; repeatable")
    sweep.add_argument("--sample", action="append", default=[], metavar="KEY=uniform|loguniform:LOW:HIGH",
                       help="a key drawn at random, --samples points per grid point; repeatable")
    sweep.add_argument("--samples", type=_non_negative_int, default=0, metavar="N")
    sweep.add_argument("--sample-seed", type=_non_negative_int, default=0, metavar="S")
    sweep.add_argument("--seeds", help="seeds: 0-11, 0,4,7 (default 0)")
    sweep.add_argument("--steps", type=_positive_int, help="agent steps per trial")
    sweep.add_argument("--trials", type=_positive_int, help="trials K per cell (default 1)")
    sweep.add_argument("--greedy-steps", type=_non_negative_int, default=None)
    sweep.add_argument("--window", type=_non_negative_int, default=0)
    sweep.add_argument("--out", type=Path, required=True, help="sweep directory (results.csv, summary.csv, cells/)")
    sweep.add_argument("--address", metavar="auto|HOST:PORT", help="join this Ray cluster (default: a local Ray)")
    sweep.add_argument("--num-cpus", type=_positive_int, default=None,
                       help="CPUs of the local Ray (default: the machine's cores)")
    sweep.add_argument("--retries", type=_non_negative_int, default=2,
                       help="reruns of a cell whose worker died (default 2)")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar and no summary")

    bench = commands.add_parser("bench", help="the leaderboard: every method on every task at equal budgets, held-out "
                                              "seeds (through the sweep); --report DIR writes its statistics")
    bench.add_argument("--tasks", help="task names, comma-separated")
    bench.add_argument("--methods", help="learner names, comma-separated, or all (every registered learner but "
                                         "aliases and study variants)")
    bench.add_argument("--budget", help="agent steps per run, comma-separated (e.g. 20000,100000)")
    bench.add_argument("--seeds", type=_positive_int, help="runs per method, task and budget (held-out seeds)")
    bench.add_argument("--out", type=Path, help="bench directory (results.csv, cells/)")
    bench.add_argument("--hparams", type=Path, metavar="FILE.json",
                       help="the tuned hyper-parameter table (default docs/results/leaderboard_hparams.json)")
    bench.add_argument("--address", metavar="auto|HOST:PORT", help="join this Ray cluster (default: a local Ray)")
    bench.add_argument("--num-cpus", type=_positive_int, default=None, help="CPUs of the local Ray")
    bench.add_argument("--retries", type=_non_negative_int, default=2)
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.add_argument("--tune", action="store_true",
                       help="run the equal-budget tuning instead (nine grid points per method, --seeds trials each on "
                            "the tuning seed, one --budget) and write the chosen table to OUT/hparams.json")
    bench.add_argument("--report", type=Path, nargs="+", metavar="DIR",
                       help="write the report of the bench in DIR instead (several DIRs: read as one bench)")
    bench.add_argument("--doc", type=Path, help="with --report: the markdown file (default docs/LEADERBOARD.md)")
    bench.add_argument("--figures", type=Path, help="with --report: figure folder (default figures/leaderboard "
                                                   "beside the doc)")
    bench.add_argument("--reps", type=_integer_at_least(10, "≥ 10"), default=2000, help="bootstrap replications")
    bench.add_argument("--label", default="", help="with --report: a line shown above the results")

    replay = commands.add_parser("replay", help="open a run's recording in the rerun viewer")
    replay.add_argument("path", type=Path, metavar="DIR|FILE.rrd")
    replay.add_argument("--web", action="store_true", help="serve it to the web viewer (a browser)")
    replay.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                        help="IP address the viewer's servers listen on (default 127.0.0.1: this machine "
                             "only; 0.0.0.0: every interface)")
    replay.add_argument("--web-port", metavar="PORT", help="port of the web viewer page, with --web (default 9090)")
    replay.add_argument("--grpc-port", metavar="PORT", help="port of the viewer's data server (default 9876)")
    replay.add_argument("--screenshot", type=Path, metavar="PNG", help="render headless to a PNG and exit")

    commands.add_parser("list", help="tasks, learners and their hyper-parameters with defaults")
    return parser


# ----------------------------------------------------------------------------- train
def _default_workers(args) -> int:
    """The stored run's worker count when resuming (its checkpoints split the trials so), else the cores."""
    if args.resume and args.out is not None:
        try:
            return int(json.loads((args.out / "config.json").read_text())["config"]["workers"])
        except (OSError, KeyError, TypeError, ValueError):
            pass  # reported by the resume itself
    return os.cpu_count() or 1


def _config_from_args(args):
    import tasks
    from npgpe.runner import RunConfig

    options = tasks.get(args.task).options
    hparams, task_kwargs = {}, {}
    for key, value in args.settings:
        (task_kwargs if key in options else hparams)[key] = value
    return RunConfig(task=args.task, agent=args.agent, steps=args.steps, trials=args.trials, seed=args.seed,
                     hparams=hparams, task_kwargs=task_kwargs, record=args.record,
                     record_trials=args.record_trials, record_every=args.record_every,
                     checkpoint_every=args.checkpoint_every, workers=args.workers or _default_workers(args),
                     window=args.window,
                     greedy_steps=-1 if args.greedy_steps is None else args.greedy_steps)


def _train(args) -> int:
    from npgpe.api import train
    from npgpe.runner import Interrupted, WorkerDied

    out = args.out
    bar = None
    try:
        config = _config_from_args(args)
        if out is None:
            out = Path("runs") / f"{config.task}-{config.agent}-seed{config.seed}"
        if not args.quiet and sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=config.steps * config.trials, unit=" trial-steps", unit_scale=True, file=sys.stderr,
                       desc=f"{config.task}/{config.agent}")

        def progress(n, mean_reward):
            bar.update(n)
            if math.isfinite(mean_reward):
                bar.set_postfix(avg_reward=f"{mean_reward:.4g}")

        # no bar, no progress callback: the loop then skips its per-step reward bookkeeping
        payload = train(config, out, resume=args.resume, force=args.force,
                        progress=progress if bar is not None else None)
    except ValueError as error:  # bad values caught by RunConfig, the learner, the task or the run directory
        raise UsageError(str(error)) from None
    except OSError as error:  # from a write: the message names the file
        if bar is not None:
            bar.close()
            bar = None
        print(f"error: cannot write {error.filename or out}: {error.strerror or error}; the files written before "
              f"are intact", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except WorkerDied as died:
        if bar is not None:
            bar.close()
            bar = None
        print(f"error: {out}: {died}", file=sys.stderr)
        return EXIT_WORKER_DIED
    except Interrupted as stop:
        if bar is not None:
            bar.close()
            bar = None
        print(f"{out}: {stop}; checkpoint in {out / 'checkpoints'}, continue with the same arguments and --resume",
              file=sys.stderr)
        return 128 + stop.signum
    finally:
        if bar is not None:
            bar.close()

    if payload.get("already_finished"):
        print(f"{out}: already finished ({payload['steps']} steps); nothing to do")
        return 0
    stopped = payload["diverged"] or payload["invalid_physics"]
    if not args.quiet:
        print(f"{out}: final average reward {payload['final_average_reward']:.6g}, "
              f"greedy {payload['greedy_average_reward']:.6g}, "
              f"{payload['trial_steps_per_second']:.0f} trial-steps/s"
              + (f", STOPPED: {payload['stop_reason']}" if stopped else ""))
    elif stopped:
        print(f"{out}: stopped: {payload['stop_reason']}", file=sys.stderr)
    return EXIT_DIVERGED if stopped else 0


# ----------------------------------------------------------------------------- sweep
def _sweep(args) -> int:
    import signal

    from npgpe import sweep

    try:
        if args.config is not None:
            given = [flag for flag, value in (("--task", args.task), ("--agent", args.agent), ("--grid", args.grid),
                                              ("--set", args.settings), ("--sample", args.sample),
                                              ("--steps", args.steps), ("--seeds", args.seeds),
                                              ("--trials", args.trials)) if value]
            if given:
                raise UsageError(f"sweep: --config holds the sweep; drop {', '.join(given)}")
            spec = sweep.Spec.from_toml(args.config)
        else:
            missing = [flag for flag, value in (("--task", args.task), ("--agent", args.agent),
                                                ("--steps", args.steps)) if not value]
            if missing:
                raise UsageError(f"sweep: {', '.join(missing)} required (or --config FILE.toml)")
            spec = sweep.Spec.from_flags(tasks=args.task, agents=args.agent, seeds=args.seeds or "0",
                                         steps=args.steps, trials=args.trials or 1, grid=args.grid, fixed=args.settings,
                                         sample=args.sample, samples=args.samples, sample_seed=args.sample_seed,
                                         greedy_steps=-1 if args.greedy_steps is None else args.greedy_steps,
                                         window=args.window)
        report = sweep.run(spec, args.out, address=args.address, retries=args.retries, num_cpus=args.num_cpus,
                           progress=not args.quiet and sys.stderr.isatty())
    except ValueError as error:
        raise UsageError(f"sweep: {error}") from None
    except OSError as error:  # a table or a cell's run directory
        print(f"error: sweep: cannot write {error.filename or args.out}: {error.strerror or error}; the cells written "
              f"before are intact, the same command runs the rest", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM while the cells run (sweep.Stopped)
        print(f"sweep: interrupted; the finished cells are in {args.out}, the same command runs the rest",
              file=sys.stderr)
        return 128 + getattr(stop, "signum", signal.SIGINT)
    if not args.quiet:
        print(sweep.format_summary(report["summary"], report["keys"]))
    print(sweep.final_line(report), file=sys.stderr)
    return 1 if report["failed"] else 0


def _bench(args) -> int:
    import signal

    from npgpe import bench

    run_flags = [flag for flag, value in (("--tasks", args.tasks), ("--methods", args.methods),
                                          ("--budget", args.budget), ("--seeds", args.seeds), ("--out", args.out),
                                          ("--hparams", args.hparams), ("--address", args.address),
                                          ("--num-cpus", args.num_cpus)) if value is not None]
    if args.report is not None:
        if run_flags or args.tune:
            raise UsageError(f"bench: --report reads a finished bench; drop {', '.join(run_flags or ['--tune'])}")
        from npgpe import leaderboard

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
    report_flags = [flag for flag, value in (("--doc", args.doc), ("--figures", args.figures),
                                             ("--label", args.label or None)) if value is not None]
    if report_flags:
        raise UsageError(f"bench: {', '.join(report_flags)} go with --report")
    missing = [flag for flag, value in (("--tasks", args.tasks), ("--methods", args.methods),
                                        ("--budget", args.budget), ("--seeds", args.seeds), ("--out", args.out))
               if value is None]
    if missing:
        raise UsageError(f"bench: {', '.join(missing)} required (or --report DIR)")
    if args.tune and args.hparams is not None:
        raise UsageError("bench: --tune centres its grid on the registered defaults; it takes no --hparams")
    try:
        run = bench.tune if args.tune else functools.partial(bench.run, hparams_file=args.hparams)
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
    from npgpe import sweep

    if "table" in report:
        print(bench.format_choice(report["table"]))
        print(f"bench: the chosen hyper-parameters are in {args.out / bench.TUNE_FILE} (pass it as --hparams)",
              file=sys.stderr)
    print(sweep.final_line(report).replace("sweep:", "bench:", 1), file=sys.stderr)
    return 1 if report["failed"] else 0


# ----------------------------------------------------------------------------- replay, list
RERUN_WEB_PORT, RERUN_GRPC_PORT = 9090, 9876  # rerun 0.41's defaults (`rerun --help`)


def _replay_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted(path.glob("run*.rrd"))
        if not files:
            raise UsageError(f"replay: {path} holds no run*.rrd recording")
        return files
    if not path.exists():
        raise UsageError(f"replay: {path} does not exist")
    if path.suffix != ".rrd":
        raise UsageError(f"replay: {path} is not an .rrd file")
    return [path]


def _replay_endpoints(args):
    """The address and the ports asked for (``{flag: port}``), each checked by binding it.

    The web viewer needs both of its ports free; the native viewer hands the files to a viewer
    already listening on its default port, so there only a port asked for is checked.
    """
    import errno
    import ipaddress
    import socket

    try:
        address = ipaddress.ip_address(args.bind)
    except ValueError:
        raise UsageError(f"replay: --bind expects an IP address such as 127.0.0.1 or 0.0.0.0, "
                         f"got {args.bind!r}") from None
    ports = {}
    for flag, text in (("--web-port", args.web_port), ("--grpc-port", args.grpc_port)):
        if text is not None:
            if not text.isdigit() or not 1 <= int(text) <= 65535:
                raise UsageError(f"replay: {flag} expects a port number 1-65535, got {text!r}")
            ports[flag] = int(text)
    if args.screenshot is not None and (args.web or args.bind != "127.0.0.1" or ports):
        raise UsageError("replay: --screenshot renders headless on a loopback port of its own; "
                         "it takes no --web, --bind or ports")
    if "--web-port" in ports and not args.web:
        raise UsageError("replay: --web-port needs --web")
    if args.web:
        checked = {"--web-port": RERUN_WEB_PORT, "--grpc-port": RERUN_GRPC_PORT, **ports}
    else:
        checked = dict(ports) or {"--bind": 0}
    family = socket.AF_INET6 if address.version == 6 else socket.AF_INET
    for flag, port in checked.items():
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((str(address), port))
            except OSError as error:
                if port == 0:
                    raise UsageError(f"replay: cannot listen on {address} ({error.strerror})") from None
                why = "is in use" if error.errno == errno.EADDRINUSE else f"cannot be listened on ({error.strerror})"
                raise UsageError(f"replay: port {port} on {address} {why}; {flag} PORT picks another") from None
    return address, ports


def _run_viewer(command: list[str]) -> int:
    """Run the viewer to its end; on Ctrl-C, SIGTERM or an error here, the viewer and its servers go too."""
    import signal
    import subprocess

    from npgpe import recording

    try:
        viewer = subprocess.Popen(command, start_new_session=True)
    except OSError as error:
        print(f"error: the rerun viewer did not start ({error})", file=sys.stderr)
        return 1
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        return viewer.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
        if viewer.poll() is None:
            recording.stop_viewer(viewer)


def _replay(args) -> int:
    """Open the run's recording files in the rerun viewer, serve them to the web viewer, or render a PNG.

    The viewer's servers (the web page and the gRPC data server, through which a client can also read
    the recording and drive the viewer) listen on loopback unless ``--bind`` names another address, and
    then a line says so: rerun's own default is every interface.
    """
    import subprocess
    from urllib.parse import quote

    from npgpe import recording

    files = [str(f) for f in _replay_files(args.path)]
    address, ports = _replay_endpoints(args)
    if args.screenshot is not None:
        try:
            recording.screenshot(files, str(args.screenshot))
        except (RuntimeError, OSError, subprocess.TimeoutExpired) as error:
            last = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
            print(f"error: the rerun viewer failed ({last}); headless screenshots need a Vulkan driver "
                  f"(Debian: apt-get install mesa-vulkan-drivers)", file=sys.stderr)
            return 1
        print(args.screenshot)
        return 0

    web_port = ports.get("--web-port", RERUN_WEB_PORT)
    grpc_port = ports.get("--grpc-port", RERUN_GRPC_PORT)
    if not address.is_loopback:
        where = f"every interface ({address})" if address.is_unspecified else str(address)
        served = f"ports {web_port} (web viewer) and {grpc_port} (data)" if args.web else f"port {grpc_port} (data)"
        print(f"replay: listening on {where}, {served}: anyone who can reach it can read this run", file=sys.stderr)
    if args.web:
        host = "127.0.0.1" if address.is_unspecified or address.is_loopback else str(address)
        host = f"[{host}]" if ":" in host else host
        data = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
        print(f"replay: web viewer at http://{host}:{web_port}/?url={data}", file=sys.stderr)
    return _run_viewer(recording.viewer_command(files, web=args.web, bind=str(address),
                                                web_port=ports.get("--web-port"),
                                                grpc_port=ports.get("--grpc-port")))


def _list(args) -> int:
    import tasks
    from npgpe.learners import default_hparams, learner_names

    for task in tasks.names():
        spec = tasks.get(task)
        options = ", ".join(f"{k}={o.default}" for k, o in spec.options.items()) or "none"
        print(f"task {task}: {spec.description}  (task options: {options})")
        for name in learner_names():
            defaults = " ".join(f"{k}={v}" for k, v in default_hparams(name, task).items())
            print(f"  {name:<11} {defaults}")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return {"train": _train, "sweep": _sweep, "bench": _bench, "replay": _replay, "list": _list}[args.command](args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
