"""``npgpe train``: K trials of a learner on a task, headless, into a run directory."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

from npgpe.cli.common import (EXIT_DIVERGED, EXIT_WORKER_DIED, EXIT_WRITE_FAILED, UsageError, non_negative_int,
                              positive_int, setting, trial_list)


def add_parser(commands) -> None:
    import tasks
    from npgpe.algorithms import learner_names

    parser = commands.add_parser("train", help="train K trials of a learner on a task (headless)")
    parser.add_argument("--task", required=True, metavar="|".join(tasks.names()) + "|gym:ID",
                        help="a registered task, or gym:ID for any gymnasium environment with Box spaces")
    parser.add_argument("--learner", "--agent", dest="learner", required=True, choices=learner_names())
    parser.add_argument("--steps", required=True, type=positive_int, help="agent steps per trial")
    parser.add_argument("--trials", type=positive_int, default=1, help="independent trials K (default 1)")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--out", type=Path, help="run directory (default runs/TASK-AGENT-seedS)")
    parser.add_argument("--set", dest="settings", type=setting, action="append", default=[], metavar="KEY=VALUE",
                       help="a learner hyper-parameter or task option (see `npgpe list`); repeatable")
    parser.add_argument("--record", action="store_true", help="write run.rrd for the rerun viewer")
    parser.add_argument("--record-trials", type=trial_list, default=[0], metavar="0,1")
    parser.add_argument("--record-every", type=positive_int, default=1, metavar="M")
    parser.add_argument("--checkpoint-every", type=non_negative_int, default=0, metavar="C")
    parser.add_argument("--resume", action="store_true", help="continue the killed run in --out")
    parser.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    parser.add_argument("--allow-infeasible", action="store_true",
                        help="run a learner whose predicted time (> 12 h) or memory (> half the machine's) "
                             "would otherwise refuse the run")
    parser.add_argument("--workers", type=positive_int, default=None,
                       help="processes (default: the number of cores; with --resume, the stored run's)")
    parser.add_argument("--window", type=non_negative_int, default=0,
                       help="steps per learning-curve point (default steps/100)")
    parser.add_argument("--greedy-steps", type=non_negative_int, default=None,
                       help="steps of the final greedy evaluation (default: the task's; 0: none)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _default_workers(args) -> int:
    """The stored run's worker count when resuming (its checkpoints split the trials so), else the cores."""
    if args.resume and args.out is not None:
        try:
            return int(json.loads((args.out / "config.json").read_text())["config"]["workers"])
        except (OSError, KeyError, TypeError, ValueError, AttributeError, RecursionError):
            pass  # reported by the resume itself
    return os.cpu_count() or 1


def _config_from_args(args):
    import tasks
    from npgpe.training import RunConfig

    options = tasks.get(args.task).options
    hparams, task_kwargs = {}, {}
    for key, value in args.settings:
        (task_kwargs if key in options else hparams)[key] = value
    return RunConfig(task=args.task, learner=args.learner, steps=args.steps, trials=args.trials, seed=args.seed,
                     hparams=hparams, task_kwargs=task_kwargs, record=args.record,
                     record_trials=args.record_trials, record_every=args.record_every,
                     checkpoint_every=args.checkpoint_every, workers=args.workers or _default_workers(args),
                     window=args.window,
                     greedy_steps=-1 if args.greedy_steps is None else args.greedy_steps)


def _progress_bar(args, config):
    """A tqdm bar of the run's trial-steps on stderr, or None: with --quiet, or when stderr is no terminal."""
    if args.quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=config.steps * config.trials, unit=" trial-steps", unit_scale=True, file=sys.stderr,
                desc=f"{config.task}/{config.learner}")


def _progress(bar):
    """train's progress callback, advancing ``bar``; None without a bar, and the loop then skips its
    per-step reward bookkeeping."""
    if bar is None:
        return None

    def progress(n, mean_reward):
        bar.update(n)
        if math.isfinite(mean_reward):
            bar.set_postfix(avg_reward=f"{mean_reward:.4g}")

    return progress


def _close(bar) -> None:
    """Close ``bar`` (None: there is none), so that a message on stderr is not drawn over; returns None, the
    caller's bar from then on (``bar = _close(bar)``)."""
    if bar is not None:
        bar.close()


def run(args) -> int:
    from npgpe.training import train
    from npgpe.training import Interrupted, WorkerDied

    out = args.out
    bar = None
    try:
        config = _config_from_args(args)
        if out is None:
            out = Path("runs") / f"{config.task}-{config.learner}-seed{config.seed}"
        bar = _progress_bar(args, config)
        payload = train(config, out, resume=args.resume, force=args.force, allow_infeasible=args.allow_infeasible,
                        progress=_progress(bar))
    except ValueError as error:  # bad values caught by RunConfig, the learner, the task or the run directory
        raise UsageError(str(error)) from None
    except OSError as error:  # from a write: the message names the file
        bar = _close(bar)
        print(f"error: cannot write {error.filename or out}: {error.strerror or error}; the files written before "
              f"are intact", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except WorkerDied as died:
        bar = _close(bar)
        print(f"error: {out}: {died}", file=sys.stderr)
        return EXIT_WORKER_DIED
    except Interrupted as stop:
        bar = _close(bar)
        if stop.step == 0:  # stopped while a stopped trial's others trained again, before any checkpoint
            print(f"{out}: {stop}; no checkpoint was written (--checkpoint-every), so the run starts over: run the "
                  f"same arguments again with --force", file=sys.stderr)
        else:
            print(f"{out}: {stop}; checkpoint in {out / 'checkpoints'}, continue with the same arguments and "
                  f"--resume", file=sys.stderr)
        return 128 + stop.signum
    finally:
        _close(bar)
    return _summary(args, out, payload)


def _which(payload: dict) -> str:
    """'; trials 4, 6 of 8 stopped, the others ran to the end' (each stopped trial stops alone)."""
    stopped = payload.get("stopped_trials") or []
    if not stopped or len(stopped) == payload["trials"]:
        return ""
    return (f"; trial{'s' if len(stopped) > 1 else ''} {', '.join(map(str, stopped))} of {payload['trials']} "
            f"stopped, the others ran to the end")


def _summary(args, out: Path, payload: dict) -> int:
    """The finished run's line (its rewards and speed, or why it stopped) and the exit status."""
    if payload.get("already_finished"):
        print(f"{out}: already finished ({payload['steps']} steps); nothing to do")
        return 0
    stopped = payload["diverged"] or payload["invalid_physics"]
    if not args.quiet:
        import tasks

        score = "return" if tasks.get(payload["task"]).episodic else "reward"  # of training episodes, or per step
        print(f"{out}: final average {score} {payload['final_average_reward']:.6g}, "
              f"greedy {payload['greedy_average_reward']:.6g}, "
              f"{payload['trial_steps_per_second']:.0f} trial-steps/s"
              + (f", STOPPED: {payload['stop_reason']}{_which(payload)}" if stopped else ""))
    elif stopped:
        print(f"{out}: stopped: {payload['stop_reason']}{_which(payload)}", file=sys.stderr)
    return EXIT_DIVERGED if stopped else 0
