"""Training every trial of a run: one chunk in this process, or one worker process per chunk.

Workers are forked, unless this process runs other threads (Python's, or rerun's native ones, which
importing rerun starts and ``threading`` does not see): a fork would copy their locks held, so then
they start from a forkserver. The plan goes over with cloudpickle and the worker registers its task,
controller and learner if it lacks them, so run-time registrations work (``start_method``).

Each worker sends its result, or its exception, through its own pipe, so a worker that ends
without a word (the out-of-memory killer's SIGKILL, a crash) is seen at once: the others are asked
to checkpoint and stop and :class:`WorkerDied` is raised. SIGTERM or SIGINT in the parent is
forwarded the same way (``signals``). The chunks' curves are merged in trial order, so a run gives
the same bytes for any number of workers.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable

import cloudpickle
import numpy as np

import tasks
from npgpe import algorithms, controllers
from npgpe.training.config import Plan, RunConfig
from npgpe.training.loop import check_resumable, train_chunk_alone
from npgpe.training.signals import STOP, Interrupted

_PROGRESS = None  # a worker's shared counter of trial-steps


class WorkerDied(RuntimeError):
    """A worker process ended without its result: killed (the out-of-memory killer's SIGKILL) or crashed."""

    def __init__(self, trials, exitcode: int | None, run_dir=None):
        how = (f"killed by {signal.Signals(-exitcode).name}" if exitcode is not None and exitcode < 0
               else f"exit status {exitcode}")
        if exitcode == -signal.SIGKILL:
            how += ", perhaps by the out-of-memory killer"
        trials = list(trials)
        where = (f"the checkpoints in {Path(run_dir) / 'checkpoints'} hold the work done; continue with the same "
                 f"arguments and --resume" if run_dir is not None else "nothing was checkpointed (no run directory)")
        which = f"trial {trials[0]}" if len(trials) == 1 else f"trials {trials[0]}–{trials[-1]}"
        super().__init__(f"the worker training {which} ended without its result ({how}); {where}")
        self.trials, self.exitcode = trials, exitcode



def _worker_main(send, counter, args) -> None:
    """A worker process: one chunk, its result (or its exception) sent back through ``send``."""
    global _PROGRESS
    _PROGRESS = counter
    STOP.become_worker()
    try:
        message = ("result", _worker(args))
    except BaseException as error:  # noqa: BLE001 - every failure crosses to the parent
        if not isinstance(error, (ValueError, OSError, KeyboardInterrupt)):
            error.add_note("in the worker process:\n" + "".join(traceback.format_exception(error)).rstrip())
        message = ("error", error)
    try:
        send.send(message)
    except Exception as unpicklable:  # noqa: BLE001 - an exception that does not pickle goes as its text
        send.send(("error", RuntimeError(f"{message[1]!r} (not picklable: {unpicklable})")))
    finally:
        send.close()


def _forward_stop(signum, frame) -> None:
    """The parent's handler: stop, and have every worker checkpoint and stop."""
    STOP.request(signum, frame)
    _stop_workers(multiprocessing.active_children(), checkpointing=True)


def _worker(args):
    plan, chunk, run_dir, resume, report = args
    if isinstance(plan, bytes):  # from a forkserver: a fresh interpreter, without run-time registrations
        plan = cloudpickle.loads(plan)
        if plan.spec.controller[0] not in controllers.CONTROLLERS:
            controllers.register_controller(plan.spec.controller[0], type(plan.controller))
        if plan.config.task not in tasks.names():
            tasks.register(plan.config.task, plan.spec)
        if plan.learner not in algorithms.learner_names():
            algorithms.register_learner(plan.learner, plan.learner_class)
    chunk_trials = len(plan.chunks[chunk])

    def progress(n, mean_reward):  # counts trial-steps, summed over the workers
        with _PROGRESS.get_lock():
            _PROGRESS.value += n * chunk_trials

    return train_chunk_alone(plan, chunk, run_dir, resume, progress if report else None)


def train_all(plan: Plan | RunConfig, run_dir: Path | None = None, resume: bool = False,
              progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Train every trial, split over ``config.workers`` processes; merge curves in trial order.

    ``progress(trial_steps, mean_reward)`` is called now and then with the trial-steps done since
    the last call (mean_reward is NaN when the workers report it). A resumed run first loads every
    checkpoint here (CheckpointError before any step). SIGTERM or SIGINT during training (with a run
    directory) checkpoints every chunk after its current step and raises :class:`Interrupted`; a worker
    process that dies (SIGKILL) stops the others the same way and raises :class:`WorkerDied`.
    """
    plan = plan if isinstance(plan, Plan) else Plan.resolve(plan)
    config = plan.config
    STOP.signum = None
    started = time.perf_counter()
    n_chunks = len(plan.chunks)
    if resume and run_dir is not None:
        check_resumable(plan, run_dir)
    if n_chunks == 1:
        parts = train_chunk_alone(plan, 0, run_dir, resume,
                                  None if progress is None else lambda n, reward: progress(n * config.trials, reward))
        signum = STOP.signum
    else:
        chunks, signum = _run_pool(plan, n_chunks, run_dir, resume, progress)
        parts = [part for chunk in chunks for part in chunk]  # each chunk's parts: its stopped trials, the rest
    interrupted = [int(p["interrupted"]) for p in parts if "interrupted" in p]
    if interrupted or signum is not None:
        STOP.signum = None  # the exception carries it: a later run in this process (or train_steps) starts clean
        raise Interrupted(signum or signal.SIGINT, min(interrupted or [config.steps]))
    wall = time.perf_counter() - started

    order = np.argsort(np.concatenate([p["trials"] for p in parts]))
    merged = {key: np.concatenate([p[key] for p in parts])[order]
              for key in ("window_reward", "param_path", "scale_path", "final_average_reward",
                          "final_mean_params", "greedy_average_reward", "state_mean", "state_std")
              if key in parts[0]}
    stops = [p["stopped"] for p in parts if p["stopped"]]
    merged["diverged"] = any(stop.get("diverged", False) for stop in stops)
    invalid = [stop["invalid_physics"] for stop in stops if "invalid_physics" in stop]
    # the earliest, as one chunk of all the trials would have stopped there
    merged["invalid_physics"] = min(invalid, key=lambda v: (v["step"], v["trial"])) if invalid else None
    merged["stop_reason"] = next((stop.get("reason") or stop["invalid_physics"]["reason"] for stop in stops), None)
    # the trials that stopped, each alone (train_chunk_alone): the others ran to the end
    merged["stopped_trials"] = sorted(int(k) for p in parts if p["stopped"] for k in p["trials"])
    merged["hparams"] = parts[0]["hparams"]
    merged["wall_seconds"] = wall
    merged["train_seconds"] = max(p["train_seconds"] for p in parts)  # the chunks train side by side
    merged["train_cpu_seconds"] = sum(p["train_cpu_seconds"] for p in parts)  # ... each on its own CPU
    merged["trial_steps_trained"] = sum(p["trial_steps_trained"] for p in parts)  # each chunk from its own start
    merged["steps_axis"] = np.minimum(np.arange(1, config.n_windows + 1) * config.window, config.steps)
    return merged


def start_method(plan: Plan) -> str:
    """How the workers of ``plan`` start: "fork" in a process without other threads, else
    "forkserver", or "fork" with a warning where the plan does not pickle or the main module cannot
    be imported again (a script read from stdin)."""
    return _start(plan)[0]


def _other_threads() -> bool:
    """Whether this process runs threads besides the main one: Python's, or rerun's native ones."""
    return threading.active_count() > 1 or "rerun_bindings" in sys.modules


def _start(plan: Plan) -> tuple[str, Any]:
    """(start method, the plan as the workers get it: pickled for a forkserver, itself for fork)."""
    if not _other_threads():
        return "fork", plan
    main = sys.modules["__main__"]  # a forkserver's worker imports it again, as spawn's does
    path = None if getattr(main, "__spec__", None) else getattr(main, "__file__", None)
    if path is not None and not os.path.isfile(path):
        why = f"the main module {path} cannot be imported again"
    else:
        try:
            return "forkserver", cloudpickle.dumps(plan)
        except Exception as error:  # noqa: BLE001 - whatever does not pickle
            why = f"the run's plan does not pickle ({type(error).__name__}: {error})"
    warnings.warn(f"{why}: the workers are forked, which can hang if another thread holds a lock",
                  RuntimeWarning, stacklevel=3)
    return "fork", plan


def _run_pool(plan: Plan, n_chunks: int, run_dir, resume: bool, progress):
    """The chunks' results from one worker process per chunk, and the stop signal this process
    got (or None).

    Each worker sends its result, or its exception, through its own pipe; the parent waits on the
    pipes, so a worker that ends without sending (killed, e.g. by the out-of-memory killer) is seen
    at once: the other workers are asked to checkpoint and stop (SIGUSR1), and :class:`WorkerDied`
    is raised (without a run directory they are ended instead). A worker's exception stops the others
    the same way, then is raised here.
    (A ``multiprocessing.Pool`` would wait for ever for a task whose worker was killed.)"""
    method, sent = _start(plan)
    context = multiprocessing.get_context(method)
    if method == "forkserver":  # the server imports the training code once (not rerun: no threads there)
        context.set_forkserver_preload(["npgpe.training.pool"])
    counter = context.Value("q", 0)
    STOP.signum = None
    workers = _start_workers(context, counter, n_chunks, sent, run_dir, resume, progress is not None)
    forwarding = threading.current_thread() is threading.main_thread() and run_dir is not None
    previous = {s: signal.signal(s, _forward_stop) for s in STOP.signals} if forwarding else {}
    waited = False
    try:
        parts, failure = _collect(plan, workers, counter, run_dir, progress)
        waited = True
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for process, receive in workers:
            receive.close()
            if not waited and process.is_alive():  # this process is leaving on an exception of its own
                process.terminate()
            process.join()
    if failure is not None:
        raise failure
    return parts, STOP.signum


def _start_workers(context, counter, n_chunks: int, sent, run_dir, resume: bool,
                   report: bool) -> list[tuple[multiprocessing.process.BaseProcess, Any]]:
    """One started worker process per chunk (``sent``: the plan as the workers get it), each beside the
    parent's end of its pipe. SIGUSR1 stays blocked while the workers start (and the forkserver, whose
    mask they inherit, starts), so a forwarded stop waits for their handler."""
    workers: list[tuple[multiprocessing.process.BaseProcess, Any]] = []
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGUSR1])
    try:
        for chunk in range(n_chunks):
            receive, send = context.Pipe(duplex=False)
            process = context.Process(target=_worker_main, daemon=True, name=f"npgpe-chunk-{chunk}",
                                      args=(send, counter, (sent, chunk, run_dir, resume, report)))
            process.start()
            send.close()  # the worker's end; closed here before the next fork so that EOF means "ended"
            workers.append((process, receive))
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGUSR1])
    return workers


def _collect(plan: Plan, workers, counter, run_dir, progress) -> tuple[list[dict | None], BaseException | None]:
    """Every chunk's result, waiting on the workers' pipes, and the first failure (None if none): once
    one fails the others are asked to stop. ``progress`` gets the trial-steps the workers count."""
    parts: list[dict | None] = [None] * len(workers)
    failure: BaseException | None = None
    waiting = {receive: chunk for chunk, (_, receive) in enumerate(workers)}
    seen = 0
    while waiting:
        for receive in multiprocessing.connection.wait(list(waiting), timeout=0.2):
            chunk = waiting.pop(receive)
            kind, value = _receive(receive, workers[chunk][0], plan.chunks[chunk], run_dir)
            if kind == "result":
                parts[chunk] = value
            elif failure is None:
                failure = value
                _stop_workers([p for p, receive in workers if receive in waiting], run_dir is not None)
        if progress is not None and counter.value > seen:
            progress(counter.value - seen, float("nan"))
            seen = counter.value
    return parts, failure


def _receive(receive, process, trials, run_dir) -> tuple[str, Any]:
    """A worker's message, ("result", its chunk's result) or ("error", its exception); for a worker that
    ended without a word, ("error", WorkerDied)."""
    try:
        kind, value = receive.recv()
    except EOFError:  # the process ended without a word
        process.join()
        kind, value = "error", WorkerDied(trials, process.exitcode, run_dir)
    return kind, value


def _stop_workers(processes, checkpointing: bool) -> None:
    """Ask workers to checkpoint after their current step and return (their SIGUSR1 handler); without a
    run directory there is nothing to keep, and they are ended (SIGTERM)."""
    for process in processes:
        with contextlib.suppress(ProcessLookupError):
            if checkpointing:
                os.kill(process.pid, signal.SIGUSR1)
            else:
                process.terminate()
