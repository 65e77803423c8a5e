"""Sweeps on Ray: a grid (and random samples) over learners × hyper-parameters × tasks × seeds, each cell
one ``npgpe.train`` run, on this machine's cores or on a Ray cluster, with the same numbers either way.

    spec = Spec.from_flags(tasks="crawler", learners="npg-w,npg-u", grid=["alpha=0.1,0.316,1"], seeds="0-11",
                           steps=20000)
    report = run_sweep(spec, "runs/sweep")           # or a list of configs; address="auto" for a cluster

A cell is a Ray task (``num_cpus=1``) that trains one config (``workers=1``) in a scratch directory of
the node it runs on and sends back its result and its run directory's files; only the driver writes,
so no shared filesystem is needed. Its identity is the SHA-256 of its config completed by the
defaults (``cell_id``): the driver writes ``OUT/cells/NAME/`` (the bytes ``npgpe train --out`` writes)
atomically as each cell arrives, and a sweep started again with the same arguments reruns only the
cells without a result there. ``OUT/results.csv`` holds one row per cell, ``OUT/summary.csv`` one per
grid point (mean, standard error and interquartile mean over its seeds), both rewritten atomically
after every cell.

Faults. A cell whose worker process dies (killed, out of memory, its node lost) is rerun up to
``retries`` times (Ray's ``max_retries``, which counts system failures only); a cell stopped by
SIGTERM or SIGINT (``npgpe.training.Interrupted``: a node drained) counts the same way (``retry_exceptions``).
Then, or at once for any other error (which a rerun would repeat: the run is deterministic), the
cell is recorded as failed with its reason and the others go on. A diverged run is a result
(``diverged`` true in its row), not a failure.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable


from npgpe.experiments.grid import (Spec, canonical, cell_id, cell_name, make_config, parse_names,  # noqa: F401
                                    parse_seeds, parse_value)
from npgpe.training import writer_lock
from npgpe.training.config import RunConfig, current_keys
from npgpe.experiments.stats import interquartile_mean, mean_se

RESULTS_FILE, SUMMARY_FILE, SPEC_FILE = "results.csv", "summary.csv", "sweep.json"



def run_cell(config: dict[str, Any]) -> dict[str, Any]:
    """Train one cell in a scratch directory and return its result and its run directory's files (the
    body of the Ray task, callable alone). ``result`` is result.json's content; ``files`` maps each
    file's path in the run directory to its bytes."""
    import socket
    import tempfile

    from npgpe.training import train
    from npgpe.training.rundir import run_files_of

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="npgpe-cell-") as scratch:
        run_dir = Path(scratch) / "run"
        result = train(config, run_dir)
        files = run_files_of(run_dir)
    result.pop("curves")
    return {"result": result, "files": files, "seconds": time.perf_counter() - started,
            "node": socket.gethostname(), "pid": os.getpid()}


def _write_cell_dir(cells_dir: Path, name: str, files: dict[str, bytes]) -> None:
    """OUT/cells/NAME with ``files``, all at once: written beside it, then renamed into place."""
    staging = cells_dir / f".staging-{name}"
    if staging.is_symlink():  # never written through, never followed by rmtree
        staging.unlink()
    elif staging.exists():
        shutil.rmtree(staging)
    for relative, content in files.items():
        target = staging / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(content)
    final = cells_dir / name
    if final.is_symlink():
        final.unlink()
    elif final.exists():
        shutil.rmtree(final)
    os.replace(staging, final)


def _arrived_cell(cells_dir: Path, config: RunConfig, keys: list[str], answer) -> dict[str, Any]:
    """A cell's row once its files, back from a worker, are checked (``rundir.check_run_files``) and written;
    files that are not a run directory's are not written, and the cell fails naming why."""
    from npgpe.training.rundir import check_run_files

    try:
        if not isinstance(answer, dict) or not isinstance(answer.get("files"), dict) \
                or not isinstance(answer.get("result"), dict):
            raise ValueError("the answer is not a result and a run directory's files")
        check_run_files(answer["files"], config)
    except ValueError as error:
        return _row(config, keys, "failed", reason=f"the worker sent back files that were not written: {error}")
    _write_cell_dir(cells_dir, cell_name(config), answer["files"])
    return _row(config, keys, "done", answer["result"])


def _stored_result(cell_dir: Path, cid: str) -> dict[str, Any] | None:
    """result.json of the finished run in ``cell_dir`` when its config is the cell's, else None."""
    try:
        config = current_keys(json.loads((cell_dir / "config.json").read_text())["config"])
        result = json.loads((cell_dir / "result.json").read_text())
        if (result.get("diverged") or result.get("invalid_physics")) and "stopped_trials" not in result:
            return None  # it stopped before a trial stopped alone: its other trials' numbers were lost, rerun it
        return result if cell_id(make_config(**config)) == cid else None
    except (OSError, KeyError, TypeError, ValueError, AttributeError, RecursionError):
        return None


# ----------------------------------------------------------------------------- tables
def _row(config: RunConfig, keys: list[str], status: str, result: dict | None = None,
         reason: str = "") -> dict[str, Any]:
    params = {**config.hparams, **config.task_kwargs}
    row = {"cell": cell_id(config)[:12], "task": config.task, "learner": config.learner, "seed": config.seed,
           "steps": config.steps, "trials": config.trials}
    row.update({key: params.get(key, "") for key in keys})
    row.update({
        "status": status,
        "final_average_reward": result["final_average_reward"] if result else math.nan,
        "greedy_average_reward": result["greedy_average_reward"] if result else math.nan,
        "diverged": bool(result["diverged"] or result["invalid_physics"]) if result else "",
        "wall_seconds": result["wall_seconds"] if result else math.nan,
        "reason": reason or (result.get("stop_reason", "") if result else ""),
        "hparams": json.dumps(result["hparams"] if result else config.hparams, sort_keys=True),
        "task_options": json.dumps(result["task_options"] if result else config.task_kwargs, sort_keys=True),
        "run_dir": f"cells/{cell_name(config)}" if result else "",
    })
    return row


def summarize(rows: list[dict[str, Any]], keys: list[str]) -> list[dict[str, Any]]:
    """One row per grid point (task, learner, swept values): over its seeds' cells (each cell's mean over
    its trials is one sample), the mean, standard error and IQM of the final and greedy average reward;
    failed cells are counted, not averaged, and diverged cells enter with what they measured."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(json.dumps(row[k]) for k in ("task", "learner", *keys)), []).append(row)
    summary = []
    for members in groups.values():
        done = [r for r in members if r["status"] == "done"]
        entry = {k: members[0][k] for k in ("task", "learner", *keys)}
        entry.update({"cells": len(members), "failed": len(members) - len(done),
                      "diverged": sum(bool(r["diverged"]) for r in done)})
        for metric in ("final_average_reward", "greedy_average_reward"):
            values = [r[metric] for r in done]
            stats = mean_se(values)
            entry.update({f"{metric}_mean": stats["mean"], f"{metric}_se": stats["se"],
                          f"{metric}_iqm": interquartile_mean(values), f"{metric}_n": stats["n"]})
        summary.append(entry)
    return summary


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Atomically: a crash leaves the previous table, never half of one."""
    text = io.StringIO()
    if rows:
        writer = csv.DictWriter(text, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    from npgpe.training.rundir import atomic_write_text

    atomic_write_text(path, text.getvalue())


def format_summary(summary: list[dict[str, Any]], keys: list[str]) -> str:
    header = ["task", "learner", *keys, "cells", "failed", "diverged", "final mean ± s.e.", "final IQM",
              "greedy mean ± s.e."]
    lines = [header]
    for s in summary:
        lines.append([str(s["task"]), str(s["learner"]), *(f"{s[k]:.4g}" if isinstance(s[k], float) else str(s[k])
                                                        for k in keys),
                      str(s["cells"]), str(s["failed"]), str(s["diverged"]),
                      f"{s['final_average_reward_mean']:.5g} ± {s['final_average_reward_se']:.2g}",
                      f"{s['final_average_reward_iqm']:.5g}",
                      f"{s['greedy_average_reward_mean']:.5g} ± {s['greedy_average_reward_se']:.2g}"])
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in lines)


# ----------------------------------------------------------------------------- the driver
def prepare_out(out: Path) -> None:
    """OUT and OUT/cells exist and can be written (ValueError naming the problem otherwise)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if (out / "cells").is_symlink():
        raise ValueError(f"{out / 'cells'} is a symbolic link: a sweep's folders must be its own (remove it)")
    try:
        (out / "cells").mkdir(parents=True, exist_ok=True)
        from npgpe.training.rundir import new_file

        probe = out / ".write-test"
        new_file(probe).close()
        probe.unlink()
    except OSError as error:
        raise ValueError(f"cannot write to --out {out}: {error.strerror or error}") from None


def validate_cells(configs: list[RunConfig]) -> None:
    """Build every distinct learner and task once (the seed changes neither), so that a bad key or
    value is one ValueError naming the cell before Ray starts."""
    from npgpe.training import validate

    seen = set()
    for config in configs:
        key = json.dumps({**config.to_json(), "seed": 0}, sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        try:
            validate(config)
        except ValueError as error:
            point = {**config.hparams, **config.task_kwargs}
            where = f"{config.task}/{config.learner} {json.dumps(point, sort_keys=True)}"
            raise ValueError(f"cell {where}: {error}") from None


def _failure_reason(error: BaseException) -> str:
    """One line: the original exception of a task error, else the Ray error's first line."""
    import ray.exceptions

    cause = getattr(error, "cause", None) if isinstance(error, ray.exceptions.RayTaskError) else None
    shown = cause if cause is not None else error
    text = " ".join(str(shown).split())
    return f"{type(shown).__name__}: {text[:300]}"


class Stopped(KeyboardInterrupt):
    """SIGTERM reached the driver while cells ran: the sweep stops as on Ctrl-C (the finished cells kept)."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by signal {signum}")
        self.signum = signum


@contextlib.contextmanager
def _stopping_on_sigterm():
    """While inside (in the main thread), SIGTERM raises :class:`Stopped`. Set after ``ray.init``, whose
    own handler would abort the process instead."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    received = []

    def stop(signum, frame):
        received.append(signum)
        raise Stopped(signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    except KeyboardInterrupt:  # ray.wait turns any exception of a signal handler into a bare KeyboardInterrupt
        if received:
            raise Stopped(received[0]) from None
        raise
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """HOST:PORT takes a TCP connection within ``timeout`` seconds; else ValueError at once (Ray itself
    retries for minutes)."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--address expects auto or HOST:PORT (the head's GCS port, 6379 by default), got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as error:
        raise ValueError(f"cannot reach the Ray cluster at --address {address}: "
                         f"{error.strerror or type(error).__name__}") from None


def connect(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Connect to the Ray cluster at ``address`` ("auto", "HOST:PORT") or start a local one with ``num_cpus``
    (default: every core), quietly (no dashboard, the workers' output not forwarded); nothing when
    connected already. True when this call made the connection (then ``ray.shutdown()`` is the caller's)."""
    import logging

    import ray

    if ray.is_initialized():
        return False
    if address not in (None, "auto") and "://" not in address:
        _check_reachable(address)
    quiet = dict(logging_level=logging.ERROR, log_to_driver=False, configure_logging=True)
    try:
        if address is None:  # "local": a new Ray even where RAY_ADDRESS names a cluster; its workers import this code
            job = ray.job_config.JobConfig(code_search_path=[str(Path(__file__).resolve().parents[2])])
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False,
                     job_config=job, **quiet)
        else:
            ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError) as error:  # no cluster there, or none running for "auto"
        where = "start a local Ray" if address is None else f"connect to the Ray cluster at --address {address}"
        raise ValueError(f"cannot {where}: {' '.join(str(error).split())[:300]}") from None
    return True


def run_sweep(cells: Spec | list[RunConfig | dict[str, Any]], out: str | os.PathLike, *, address: str | None = None,
        retries: int = 2, num_cpus: int | None = None, swept_keys: list[str] | None = None,
        progress: bool = False, on_cell: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run every cell without a result in ``out`` on Ray; write the run directories and the tables.

    ``cells`` is a Spec or a list of configs (dicts or RunConfig; ``workers`` is set to 1). ``address``
    None starts a local Ray with ``num_cpus`` (default: the machine's cores), "auto" or "HOST:PORT" joins
    a running cluster; an existing ``ray.init`` connection is used as it is. ``swept_keys`` names the
    hyper-parameter columns of the tables (default: the spec's swept keys, or those whose values differ
    between the cells). ``progress`` shows a bar over trial-steps on stderr; ``on_cell(row)`` is called
    as each cell's row is written. Bad input raises ValueError before Ray starts.

    Returns {"rows", "summary", "done", "failed", "reused", "ran", "wall_seconds",
    "trial_steps_per_second", "out", "keys"}; ``ran`` lists the ids of the cells run by this call, and
    trial-steps/s counts the cells finished by it.
    """
    started = time.perf_counter()
    out = Path(out)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"--retries must be a non-negative integer, got {retries!r}")
    configs, keys, spec_json = _resolve_cells(cells, swept_keys)
    ids = [cell_id(c) for c in configs]
    validate_cells(configs)
    if address not in (None, "auto") and "://" not in address:
        _check_reachable(address)
    prepare_out(out)
    with writer_lock.held(out):
        return _sweep_into(out, configs, ids, keys, spec_json, started, address=address, num_cpus=num_cpus,
                           retries=retries, progress=progress, on_cell=on_cell)


def _sweep_into(out: Path, configs: list[RunConfig], ids: list[str], keys: list[str], spec_json, started: float, *,
                address, num_cpus, retries, progress, on_cell) -> dict[str, Any]:
    """``run_sweep`` once ``out`` is held: the stored cells reused, the others run, the tables written."""
    from npgpe.training.rundir import write_json

    cells_dir = out / "cells"
    for stale in cells_dir.glob(".staging-*"):
        shutil.rmtree(stale, ignore_errors=True)
    write_json(out / SPEC_FILE, spec_json)

    rows: dict[str, dict[str, Any]] = {}
    todo = []
    for config, cid in zip(configs, ids):
        stored = _stored_result(cells_dir / cell_name(config), cid)
        if stored is None:
            todo.append(config)
        else:
            rows[cid] = _row(config, keys, "done", stored)
    reused = len(rows)

    def arrived(config: RunConfig, row: dict[str, Any]) -> None:  # a cell's row, and the tables written anew
        rows[cell_id(config)] = row
        _write_tables(out, [rows[cid] for cid in ids if cid in rows], keys)
        if on_cell is not None:
            on_cell(row)

    _write_tables(out, [rows[cid] for cid in ids if cid in rows], keys)
    ran, trial_steps = (_run_on_ray(todo, cells_dir, keys, address, num_cpus, retries, progress, arrived)
                        if todo else ([], 0))

    ordered = [rows[cid] for cid in ids]
    wall = time.perf_counter() - started
    failed = sum(r["status"] == "failed" for r in ordered)
    return {"rows": ordered, "summary": summarize(ordered, keys), "done": len(ordered) - failed, "failed": failed,
            "reused": reused, "ran": ran, "wall_seconds": wall,
            "trial_steps_per_second": trial_steps / wall if trial_steps else 0.0, "out": str(out), "keys": keys}


def _resolve_cells(cells, swept_keys) -> tuple[list[RunConfig], list[str], dict[str, Any]]:
    """The sweep's configs (``workers`` = 1), the swept keys of its tables and what spec.json holds."""
    if isinstance(cells, Spec):
        configs, keys, spec_json = cells.cells(), swept_keys or cells.swept_keys(), cells.to_json()
    else:
        configs = [make_config(**{**(c.to_json() if isinstance(c, RunConfig) else dict(c)), "workers": 1})
                   for c in cells]
        keys = swept_keys if swept_keys is not None else _differing_keys(configs)
        spec_json = {"cells": [canonical(c) for c in configs]}
    if not configs:
        raise ValueError("the sweep has no cell")
    ids = [cell_id(c) for c in configs]
    if len(set(ids)) != len(ids):
        raise ValueError("the sweep lists a cell twice (two configs are equal once completed by the defaults)")
    return configs, keys, spec_json


def _write_tables(out: Path, ordered: list[dict[str, Any]], keys: list[str]) -> None:
    _write_csv(out / RESULTS_FILE, ordered)
    _write_csv(out / SUMMARY_FILE, summarize(ordered, keys))


def _run_on_ray(todo: list[RunConfig], cells_dir: Path, keys: list[str], address, num_cpus, retries: int,
                progress: bool, arrived: Callable[[RunConfig, dict[str, Any]], None]) -> tuple[list[str], int]:
    """Run ``todo`` as Ray tasks, one CPU each; each cell's directory and row are written as it arrives
    (``arrived``). The ids run and the trial-steps done. On an interrupt or an error the cells still
    running are stopped and their results dropped."""
    import ray

    from npgpe.training import Interrupted

    ran, trial_steps, bar, pending = [], 0, None, {}
    owned = connect(address, num_cpus)
    with _stopping_on_sigterm():  # SIGTERM: as Ctrl-C
        try:
            # SPREAD: cells over every node with a free CPU; the default packs them on the driver's node
            # while it keeps up (short cells there reuse one worker and leave the other nodes idle)
            remote = ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(run_cell)
            pending = {remote.options(max_retries=retries, retry_exceptions=[Interrupted],
                                      name=f"cell:{cell_name(c)}").remote(c.to_json()): c for c in todo}
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=sum(c.steps * c.trials for c in todo), unit=" trial-steps", unit_scale=True,
                           file=sys.stderr, desc=f"sweep {len(todo)} cells")
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                config = pending.pop(ref)
                try:
                    answer = ray.get(ref)
                except ray.exceptions.RayError as error:
                    row = _row(config, keys, "failed", reason=_failure_reason(error))
                else:
                    row = _arrived_cell(cells_dir, config, keys, answer)
                    trial_steps += config.steps * config.trials * (row["status"] == "done")
                ran.append(cell_id(config))
                arrived(config, row)
                if bar is not None:
                    bar.update(config.steps * config.trials)
        finally:
            with contextlib.suppress(Exception):
                # a force-cancel racing a task's completion aborts Ray 2.61's driver ("Tried to complete
                # task that was not pending", seen once in the SIGTERM test): leave the finished ones be
                finished, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0)
                for ref in finished:
                    del pending[ref]
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            if bar is not None:
                bar.close()
            if owned:
                ray.shutdown()
    return ran, trial_steps


def _differing_keys(configs: list[RunConfig]) -> list[str]:
    values: dict[str, set[str]] = {}
    for c in configs:
        for key, value in {**c.hparams, **c.task_kwargs}.items():
            values.setdefault(key, set()).add(json.dumps(value, sort_keys=True))
    keys = [k for k, v in values.items() if len(v) > 1]
    return keys or list(values)


def final_line(report: dict[str, Any]) -> str:
    return (f"sweep: {report['done']} cells done ({report['reused']} from before), {report['failed']} failed, "
            f"{report['wall_seconds']:.1f} s, {report['trial_steps_per_second']:.0f} trial-steps/s")


__all__ = ["Spec", "Stopped", "canonical", "cell_id", "cell_name", "connect", "final_line", "format_summary",
           "make_config", "parse_seeds", "parse_value", "run_cell", "run_sweep", "summarize"]
