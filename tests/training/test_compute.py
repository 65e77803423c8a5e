"""The compute axis of a run (docs/RESULTS.md, equal compute): CPU seconds of the process that trained,
not wall-clock seconds, so that a pause or a busy core does not count against a learner."""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest

from npgpe.training import Plan, RunConfig, train, train_chunk
from npgpe.training.loop import train_chunk_alone
from npgpe.training.callbacks import Callback


class _Pause(Callback):
    """Sleeps at every window's end: wall time that is not CPU time."""

    def __init__(self, seconds: float):
        self.seconds, self.slept = seconds, 0.0

    def on_window(self, chunk, index: int) -> None:
        time.sleep(self.seconds)
        self.slept += self.seconds


def test_a_pause_counts_in_wall_seconds_and_not_in_cpu_seconds():
    config = RunConfig(task="lqr", learner="npg-w", steps=400, trials=2, seed=1, workers=1, window=100,
                       greedy_steps=0)
    pause = _Pause(0.1)
    part = train_chunk(Plan.resolve(config), callbacks=[pause])
    assert pause.slept == 0.4
    assert part["train_seconds"] >= pause.slept
    assert 0 < part["train_cpu_seconds"] < part["train_seconds"] - 0.8 * pause.slept


def test_the_run_reports_cpu_seconds_per_trial_step(tmp_path):
    """Against this process's own CPU clock around the run (workers = 1: the training is in this process):
    the run's CPU seconds are a part of it, most of it for a run this long, and the rate divides by the
    agent steps of all trials."""
    config = RunConfig(task="crawler", learner="npg-u", steps=6000, trials=3, seed=2, workers=1, window=100,
                       greedy_steps=0)
    before = time.process_time()
    result = train(config, tmp_path / "run")
    around = time.process_time() - before
    stored = json.loads((tmp_path / "run" / "result.json").read_text())
    assert stored["train_cpu_seconds"] == result["train_cpu_seconds"]
    assert 0.5 * around < stored["train_cpu_seconds"] <= around
    assert np.isclose(stored["cpu_seconds_per_trial_step"], stored["train_cpu_seconds"] / (6000 * 3))


def test_a_run_that_stops_early_counts_the_steps_it_took():
    """VPG(w) on Swimmer with its defaults overflows its trace (docs/SUITE.md): its rates divide by the
    steps it took before it stopped, all trials, not by the budget; a trial stops alone and the others
    train again without it, and those steps count too."""
    config = RunConfig(task="swimmer", learner="vpg-w", steps=3000, trials=3, seed=3000, workers=1, window=100,
                       greedy_steps=0)
    part = train_chunk(Plan.resolve(config))
    assert part["stopped"].get("diverged"), part["stopped"]
    step = int(re.search(r"after step (\d+)", part["stopped"]["reason"]).group(1))
    assert part["trial_steps_trained"] == step * 3 < 3000 * 3
    parts = train_chunk_alone(Plan.resolve(config))
    assert parts[0]["trial_steps_trained"] == step * 3  # the first attempt, all three trials to the stop
    taken = sum(p["trial_steps_trained"] for p in parts)
    result = train(config)
    assert result["diverged"] and result["cpu_seconds_per_trial_step"] == result["train_cpu_seconds"] / taken


class _Threads(Callback):
    """Records the BLAS libraries' thread counts while the run trains."""

    def on_start(self, chunk, start: int) -> None:
        from threadpoolctl import threadpool_info

        self.seen = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_training_holds_blas_to_one_thread_unless_told(monkeypatch):
    """On a busy machine OpenBLAS's threads wait for each other (tools/bench_blas_threads.py); a training
    process keeps one, and NPGPE_BLAS_THREADS sets another number. The limit ends with the run."""
    from threadpoolctl import threadpool_info

    config = RunConfig(task="lqr", learner="npg-u", steps=50, trials=1, seed=1, workers=1, window=50, greedy_steps=0)
    before = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    assert before, "numpy has a BLAS that threadpoolctl sees"
    threads = _Threads()
    train_chunk(Plan.resolve(config), callbacks=[threads])
    assert threads.seen and set(threads.seen) == {1}
    assert [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"] == before
    monkeypatch.setenv("NPGPE_BLAS_THREADS", "2")
    train_chunk(Plan.resolve(config), callbacks=[threads])
    assert set(threads.seen) == {min(2, max(before))}
    monkeypatch.setenv("NPGPE_BLAS_THREADS", "zero")
    with pytest.raises(ValueError, match="NPGPE_BLAS_THREADS"):
        train_chunk(Plan.resolve(config))
