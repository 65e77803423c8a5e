"""Fault injection: what a user meets when a run goes wrong, with real files, processes and signals.

Corrupted checkpoints, changed arguments on resume (and extending a run), a full or read-only
filesystem and a removed run directory, physically invalid states, and SIGTERM / SIGINT during
training. The small filesystems are tmpfs mounts the test makes (root only; skipped otherwise).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from npgpe import training as runner
from npgpe.training import Interrupted, loop, pool
from npgpe.training.callbacks import Callback
from npgpe.training import default_hparams
from npgpe.cli import EXIT_WRITE_FAILED, main
from test_cli import _assert_same_run  # the learning keys and curves of two runs, compared exactly
from tasks import crawler

CLI = [sys.executable, "-m", "npgpe.cli"]
LQR = ["--task", "lqr", "--learner", "npg-w", "--trials", "2", "--seed", "4"]
CRAWLER = ["--task", "crawler", "--learner", "npgpe", "--trials", "2", "--seed", "2"]


def _cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "train", "--quiet", *args], capture_output=True, text=True, timeout=timeout)


def _one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _train(out: Path, *args: str) -> int:
    return main(["train", "--out", str(out), "--quiet", *args])


def _checkpoint_step(path: Path) -> int:
    with np.load(path, allow_pickle=False) as saved:
        assert all(np.isfinite(saved[k]).all() for k in saved.files if k.startswith("learner/"))
        return int(saved["step"])


# ----------------------------------------------------------------------------- 1. corrupted checkpoints
def _truncated(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:3000])


def _not_an_npz(path: Path) -> None:
    path.write_text("step,reward\n1,0.5\n")


def _one_array(path: Path) -> None:
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))


def _rewritten(path: Path, change) -> None:
    with np.load(path, allow_pickle=False) as saved:
        arrays = {k: saved[k] for k in saved.files}
    change(arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


CORRUPTIONS = {
    "truncated": (_truncated, "is truncated (its zip directory is missing)"),
    "not-an-npz": (_not_an_npz, "is not an npz file"),
    "one-npy-array": (_one_array, "holds one .npy array, not an npz archive"),
    "missing-key": (lambda p: _rewritten(p, lambda a: a.pop("learner/theta")), "lacks the array learner/theta"),
    "extra-key": (lambda p: _rewritten(p, lambda a: a.update(extra=np.zeros(2))), "unexpected array extra"),
    "wrong-shape": (lambda p: _rewritten(p, lambda a: a.update({"learner/theta": np.zeros((2, 7))})),
                    "learner/theta has shape (2, 7)"),
    "other-format": (lambda p: _rewritten(p, lambda a: a.update(format=np.array(1))), "has format 1"),
}


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory) -> dict[int, Path]:
    """Runs killed (as it were) after their checkpoints: result.json removed; one per worker count."""
    runs = {}
    for workers in (1, 2):
        out = tmp_path_factory.mktemp("checkpointed") / f"w{workers}"
        assert _train(out, *LQR, "--steps", "300", "--checkpoint-every", "100", "--workers", str(workers)) == 0
        (out / "result.json").unlink()
        runs[workers] = out
    return runs


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_corrupted_checkpoint_is_one_line_exit_2_and_left_as_it_is(tmp_path, capsys, checkpointed, corruption,
                                                                   workers):
    out = tmp_path / "run"
    shutil.copytree(checkpointed[workers], out)
    damaged = out / "checkpoints" / f"chunk-{workers - 1}.npz"  # with a pool, the second worker's
    corrupt, named = CORRUPTIONS[corruption]
    corrupt(damaged)
    before = _snapshot(out)
    assert _train(out, *LQR, "--steps", "300", "--workers", str(workers), "--resume") == 2
    line = _one_line(capsys.readouterr().err)
    assert str(damaged) in line and named in line, line
    assert _snapshot(out) == before


def test_a_checkpoint_error_raised_in_a_pool_worker_reaches_the_caller(tmp_path, checkpointed):
    """The parent loads every checkpoint before the pool starts; should a file change after that, the
    worker's own CheckpointError still crosses the pool whole."""
    out = tmp_path / "run"
    shutil.copytree(checkpointed[2], out)
    _truncated(out / "checkpoints" / "chunk-1.npz")
    config = runner.RunConfig(task="lqr", learner="npg-w", steps=300, trials=2, seed=4, workers=2, checkpoint_every=100)
    with pytest.raises(runner.CheckpointError, match="chunk-1.npz is truncated"):
        pool._run_pool(runner.Plan.resolve(config), 2, out, True, None)


def test_corrupted_checkpoint_through_a_real_process(tmp_path, checkpointed):
    out = tmp_path / "run"
    shutil.copytree(checkpointed[2], out)
    _truncated(out / "checkpoints" / "chunk-1.npz")
    before = _snapshot(out)
    done = _cli("--out", str(out), *LQR, "--steps", "300", "--workers", "2", "--resume")
    assert done.returncode == 2
    assert "chunk-1.npz is truncated" in _one_line(done.stderr)
    assert _snapshot(out) == before


# ----------------------------------------------------------------------------- 2. resume with other arguments
@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("finished") / "run"
    assert _train(out, *CRAWLER, "--steps", "100", "--workers", "1") == 0
    return out


def _variant_model(tmp_path: Path, timestep: str = "0.01", kp: str = "3") -> Path:
    xml = crawler.MODEL_PATH.read_text().replace('timestep="0.01"', f'timestep="{timestep}"')
    path = tmp_path / f"crawler-dt{timestep}-kp{kp}.xml"
    path.write_text(xml.replace('kp="3"', f'kp="{kp}"'))
    return path


FINISHED = {"--task": "crawler", "--learner": "npgpe", "--trials": "2", "--seed": "2", "--steps": "100"}
RESUME_CHANGES = {  # id: (flags replaced, flags added, words the line must hold)
    "learner": ({"--learner": "npg-w"}, [], ["learner (stored 'npgpe', given 'npg-w')"]),
    "seed": ({"--seed": "5"}, [], ["seed (stored 2, given 5)"]),
    "trials": ({"--trials": "3"}, [], ["trials (stored 2, given 3)"]),
    "hyper-parameter": ({}, ["--set", "alpha=0.5"],
                        [f"hparams.alpha (stored {default_hparams('npg-w', 'crawler')['alpha']}, given 0.5)"]),
    "two-keys": ({"--seed": "1"}, ["--set", "init_std=2"], ["hparams.init_std", "seed (stored 2, given 1)"]),
    "model": ({}, ["--set", "model=VARIANT"], ["task_kwargs.model (stored None, given '"]),
    "fewer-steps": ({"--steps": "50"}, [], ["--steps 50 is smaller than the stored run's 100"]),
    "default-window-grows": ({"--steps": "200"}, [], ["window from 1 to 2 steps; pass --window 1"]),
    # the last 10 % of 105 steps are steps 96..105, begun before step 101; of 111 steps: 101..111
    "tail-before-checkpoint": ({"--steps": "105"}, ["--window", "1"], ["step 96, before step 101",
                                                                       "extend to --steps 111 or more"]),
    "other-window": ({}, ["--window", "5"], ["window (stored 1, given 5)"]),
}


def test_a_run_begun_under_other_defaults_resumes_with_what_it_ran_with(tmp_path, capsys):
    """A run written before a learner default changed (here the crawler's NPG(u) trust_kl, 0 then 10; its
    config.json holds no ``ran_with``, its result.json the hyper-parameters it ran with): resuming without
    the old value is a one-line error naming the change, not a failure inside the checkpoint; with it,
    the run extends to what a run begun with it gives, bit for bit."""
    base = {"task": "crawler", "learner": "npg-u", "trials": 2, "seed": 5, "workers": 1, "window": 100}
    out = tmp_path / "run"
    runner.train({**base, "steps": 1000, "hparams": {"trust_kl": 0.0}, "checkpoint_every": 1000}, out)
    stored = json.loads((out / "config.json").read_text())
    assert stored["ran_with"]["hparams"]["trust_kl"] == 0.0  # written today, so such a resume needs nothing
    stored["config"]["hparams"] = {}  # as written before the default changed: the run gave no trust_kl
    del stored["ran_with"]
    (out / "config.json").write_text(json.dumps(stored))
    before = _snapshot(out)
    with pytest.raises(ValueError, match=r"hparams\.trust_kl \(stored 0\.0, given 10\.0\)"):
        runner.train({**base, "steps": 3000}, out, resume=True)
    assert _snapshot(out) == before
    resumed = runner.train({**base, "steps": 3000, "hparams": {"trust_kl": 0.0}}, out, resume=True)
    fresh = runner.train({**base, "steps": 3000, "hparams": {"trust_kl": 0.0}})
    assert resumed["final_average_reward_per_trial"] == fresh["final_average_reward_per_trial"]
    assert np.array_equal(resumed["curves"]["window_reward"], fresh["curves"]["window_reward"])


@pytest.mark.parametrize("change", list(RESUME_CHANGES))
def test_resume_with_other_arguments_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, finished, change):
    replaced, added, named = RESUME_CHANGES[change]
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    before = _snapshot(out)
    added = [f"model={_variant_model(tmp_path, kp='4')}" if a == "model=VARIANT" else a for a in added]
    argv = [x for flag, value in {**FINISHED, **replaced}.items() for x in (flag, value)]
    assert _train(out, *argv, *added, "--resume") == 2
    line = _one_line(capsys.readouterr().err)
    for words in named:
        assert words in line, line
    assert _snapshot(out) == before


def test_finished_run_resumed_with_the_same_arguments_says_so(tmp_path, capsys, finished):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    before = _snapshot(out)
    alpha = default_hparams("npg-w", "crawler")["alpha"]  # the default given explicitly is no change
    assert _train(out, *CRAWLER, "--steps", "100", "--workers", "2", "--set", f"alpha={alpha}", "--resume") == 0
    assert "already finished" in capsys.readouterr().out  # an explicit default is no change
    assert _snapshot(out) == before


@pytest.mark.heavy
@pytest.mark.parametrize("workers", [1, 2])
def test_larger_steps_extend_a_finished_run_to_the_bytes_of_a_longer_run(tmp_path, workers):
    short, reference = tmp_path / "short", tmp_path / "reference"
    args = [*CRAWLER, "--workers", str(workers), "--window", "10"]
    assert _train(short, *args, "--steps", "300") == 0
    assert _train(short, *args, "--steps", "600", "--resume") == 0
    assert _train(reference, *args, "--steps", "600") == 0
    _assert_same_run(short, reference)
    assert json.loads((short / "config.json").read_text())["config"]["steps"] == 600
    assert _train(short, *args, "--steps", "600", "--resume") == 0  # now finished at the new horizon


def test_the_shortest_extension_offered_is_exact(tmp_path, finished):
    """100 → 111 steps: the final average's tail (the last 11 steps) begins right where the run continues."""
    out, reference = tmp_path / "run", tmp_path / "reference"
    shutil.copytree(finished, out)
    args = [*CRAWLER, "--workers", "1", "--window", "1", "--steps", "111"]
    assert _train(out, *args, "--resume") == 0
    assert _train(reference, *args) == 0
    _assert_same_run(out, reference)


def test_an_extension_refused_for_a_window_closed_short(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, *LQR, "--steps", "150", "--window", "100") == 0
    before = _snapshot(out)
    assert _train(out, *LQR, "--steps", "1000", "--window", "100", "--resume") == 2
    assert "closed short" in _one_line(capsys.readouterr().err)
    assert _snapshot(out) == before


# ----------------------------------------------------------------------------- 3. failed writes
@pytest.fixture
def small_fs(tmp_path):
    """Mount a tmpfs of a given size at a fresh directory (root only); unmounted afterwards."""
    mounts = []

    def mount(size: str) -> Path:
        if os.geteuid() != 0 or shutil.which("mount") is None:
            pytest.skip("mounting a small tmpfs needs root and mount(8)")
        point = tmp_path / f"fs{len(mounts)}"
        point.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)],
                              capture_output=True, text=True)
        if done.returncode:
            pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
        mounts.append(point)
        return point

    yield mount
    for point in mounts:
        subprocess.run(["umount", "-l", str(point)], capture_output=True)


def _assert_write_failure(done: subprocess.CompletedProcess, paths: list[Path], strerror: str) -> None:
    """Exit 74 and one line naming one of ``paths`` (the file being written) and the OS error."""
    assert done.returncode == EXIT_WRITE_FAILED, done.stderr
    line = _one_line(done.stderr)
    assert any(line.startswith(f"error: cannot write {path}: {strerror}") for path in paths), line


@pytest.mark.heavy
@pytest.mark.parametrize("workers", [1, 2])
def test_a_full_disk_while_recording_is_one_line_and_keeps_the_last_checkpoint(tmp_path, small_fs, workers):
    """The rrd (190 kB of geometry, then 0.6 kB a step) fills a 512 kB filesystem after a few hundred
    steps: one line naming it, no hang, no traceback; the last checkpoints are readable and (checked
    with one worker, the other case's resume is the signal tests') copied to a disk with room, resume
    to the uninterrupted run's bytes."""
    out = small_fs("512k") / "run"
    args = [*CRAWLER, "--steps", "1000", "--workers", str(workers), "--checkpoint-every", "100"]
    done = _cli("--out", str(out), *args, "--record", timeout=120)
    files = [out / "run.rrd", *(out / "checkpoints" / f"chunk-{c}.npz" for c in range(workers))]
    _assert_write_failure(done, files, "No space left on device")  # the rrd, or a checkpoint hit it first
    assert json.loads((out / "config.json").read_text())["config"]["steps"] == 1000
    steps = [_checkpoint_step(p) for p in sorted((out / "checkpoints").glob("chunk-*.npz"))]
    assert len(steps) == workers and 0 < min(steps) < 1000
    if workers > 1:
        return
    moved, reference = tmp_path / "moved", tmp_path / "reference"
    shutil.copytree(out, moved)
    assert _train(moved, *args, "--resume") == 0
    assert _train(reference, *args) == 0
    _assert_same_run(moved, reference)


def _train_until_first_checkpoint(out: Path):
    """A long LQR run in a real process, returned once its first checkpoint exists (or after 60 s)."""
    proc = subprocess.Popen([*CLI, "train", "--quiet", "--out", str(out), *LQR, "--steps", "200000",
                             "--checkpoint-every", "2000", "--workers", "1"], stderr=subprocess.PIPE, text=True)
    checkpoint = out / "checkpoints" / "chunk-0.npz"
    deadline = time.monotonic() + 60
    while not checkpoint.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    return proc, checkpoint, deadline


def test_a_filesystem_turned_read_only_mid_run(small_fs):
    point = small_fs("4m")
    out = point / "run"
    proc, checkpoint, deadline = _train_until_first_checkpoint(out)
    while proc.poll() is None and time.monotonic() < deadline:  # busy while a checkpoint is being written
        if subprocess.run(["mount", "-o", "remount,ro", str(point)], capture_output=True).returncode == 0:
            break
        time.sleep(0.01)
    _, err = proc.communicate(timeout=60)
    done = subprocess.CompletedProcess(proc.args, proc.returncode, "", err)
    _assert_write_failure(done, [checkpoint], "Read-only file system")
    assert 0 < _checkpoint_step(checkpoint) < 200000
    assert json.loads((out / "config.json").read_text())["config"]["steps"] == 200000


def test_a_run_directory_removed_mid_run(tmp_path):
    out = tmp_path / "run"
    proc, checkpoint, deadline = _train_until_first_checkpoint(out)
    shutil.rmtree(out)
    _, err = proc.communicate(timeout=60)
    done = subprocess.CompletedProcess(proc.args, proc.returncode, "", err)
    _assert_write_failure(done, [checkpoint], "No such file or directory")


def test_an_unwritable_run_directory_is_refused_before_training(small_fs, capsys):
    point = small_fs("64k")
    assert subprocess.run(["mount", "-o", "remount,ro", str(point)], capture_output=True).returncode == 0
    assert _train(point / "run", *LQR, "--steps", "50") == 2
    assert "Read-only file system" in _one_line(capsys.readouterr().err)


def test_a_trial_that_diverges_stops_alone_whatever_the_workers():
    """A diverging trial stops alone: the others run to the end with the numbers they have in any batch, so
    one, four or eight workers give the same bytes; the stopped trials' scores are NaN and named. (VPG(w)
    at α = 10 on crawler3, seed 3000: trials 4 and 6 diverge within 20 steps.)"""
    base = dict(task="crawler3", learner="vpg-w", steps=300, trials=8, seed=3000, hparams={"alpha": 10.0})
    runs = [runner.train({**base, "workers": w}) for w in (1, 4, 8)]
    one = runs[0]
    assert one["diverged"] and one["stopped_trials"] == [4, 6] and "trial 4" in one["stop_reason"]
    final = np.array(one["final_average_reward_per_trial"])
    assert np.isnan(final[[4, 6]]).all() and np.isfinite(np.delete(final, [4, 6])).all()
    for other in runs[1:]:  # eight workers: each trial alone in its own process, the independent computation
        for key in ("final_average_reward_per_trial", "greedy_average_reward_per_trial", "final_mean_params"):
            assert np.array_equal(np.array(one[key]), np.array(other[key]), equal_nan=True), key
        assert np.array_equal(one["curves"]["window_reward"], other["curves"]["window_reward"], equal_nan=True)
        assert other["stopped_trials"] == [4, 6]


class _SignalAt(Callback):
    """Sends this process ``signum`` at step ``at`` (None: as the chunk ends); the last step it saw."""

    def __init__(self, signum: int, at: int | None):
        self.signum, self.at, self.last = signum, at, None

    def on_step(self, chunk, t, s, u, r) -> None:
        self.last = t
        if t == self.at:
            os.kill(os.getpid(), self.signum)

    def on_end(self, chunk) -> None:
        if self.at is None:
            os.kill(os.getpid(), self.signum)


@pytest.mark.parametrize("call,at", [(3, 50), (1, None)], ids=["in-the-last-rerun", "as-the-first-attempt-ends"])
def test_a_signal_during_the_rerun_of_a_stopped_trial_stops_it_and_resume_loses_nothing(tmp_path, monkeypatch,
                                                                                         call, at):
    """A stop signal while a chunk's other trials train again without the stopped one (which keeps no
    checkpoints), or as the attempt that stopped ends, stops the run before the rerun goes on; the run is
    interrupted at the step its checkpoint holds, and --resume from there ends with the uninterrupted run's
    numbers. (The same diverging run as above: trials 4 and 6 stop within 20 steps, trial 4 after the
    checkpoint at step 5; the last rerun is without both.)"""
    config = dict(task="crawler3", learner="vpg-w", steps=300, trials=8, seed=3000, hparams={"alpha": 10.0},
                  workers=1, checkpoint_every=5)
    uninterrupted = runner.train(config)
    real, calls, signal_at = loop.train_chunk, [], _SignalAt(signal.SIGTERM, at)

    def signalled(plan, index=0, run_dir=None, resume=False, progress=None, callbacks=(), catch_stop=None):
        calls.append(plan.chunks[index])
        more = [signal_at] if len(calls) == call else []
        return real(plan, index, run_dir, resume, progress, [*callbacks, *more], catch_stop)

    monkeypatch.setattr(loop, "train_chunk", signalled)
    with pytest.raises(Interrupted) as stop:
        runner.train(config, tmp_path / "run")
    monkeypatch.undo()
    assert len(calls) == call and loop.STOP.signum is None  # nothing trained after the signal; no stale flag
    if at is not None:
        assert {4, 6}.isdisjoint(calls[2]) and signal_at.last == at  # stopped after the step the signal came in
    step = _checkpoint_step(tmp_path / "run" / "checkpoints" / "chunk-0.npz")
    assert stop.value.signum == signal.SIGTERM and stop.value.step == step and 0 < step < 20
    assert not (tmp_path / "run" / "result.json").exists()
    resumed = runner.train(config, tmp_path / "run", resume=True)
    assert resumed["stopped_trials"] == uninterrupted["stopped_trials"] == [4, 6]
    for key in ("final_average_reward_per_trial", "greedy_average_reward_per_trial", "final_mean_params"):
        assert np.array_equal(np.array(resumed[key]), np.array(uninterrupted[key]), equal_nan=True), key


def _recorded_rewards(run_dir: Path) -> dict[int, dict[int, float]]:
    """trial → {step: reward} of a run's recordings (run*.rrd), read back with RrdReader; each step of each
    trial in at most one file."""
    from rerun.chunk import RrdReader

    rewards: dict[int, dict[int, float]] = {}
    for path in sorted(run_dir.glob("run*.rrd")):
        for chunk in RrdReader(path).stream():
            entity = str(chunk.entity_path)
            if chunk.is_static or not entity.endswith("/reward"):
                continue
            batch = chunk.to_record_batch()
            trial = rewards.setdefault(int(entity.split("/")[2]), {})
            for step, row in zip(batch.column("step").to_pylist(), batch.column("Scalars:scalars").to_pylist()):
                assert step not in trial, f"{path.name}: step {step} of {entity} recorded twice"
                trial[step] = row[0]
    return rewards


@pytest.mark.parametrize("workers", [1, 3])
def test_a_recording_covers_the_whole_run_of_its_trials_when_another_stops(tmp_path, workers):
    """Each rerun without a stopped trial records the steps after those recorded before it: the run's files
    hold trial 0, which runs to the end, for all 300 steps, each once, with the rewards of trial 0 trained
    alone (a run of one trial); trials 4 and 6, which stop (4 in the first attempt, 6 in the first rerun),
    up to their stops. The stop's reason names the run's trial, not its row in a worker's chunk."""
    out = tmp_path / "run"
    result = runner.train(dict(task="crawler3", learner="vpg-w", steps=300, trials=8, seed=3000,
                               hparams={"alpha": 10.0}, workers=workers, record=True, record_trials=[0, 4, 6]), out)
    assert result["stopped_trials"] == [4, 6]
    assert any(f" of trial {k} is not finite" in result["stop_reason"] for k in (4, 6))
    assert sorted(p.name for p in out.glob("*.rrd")) == ["run-1.rrd", "run-2.rrd", "run.rrd"]
    recorded = _recorded_rewards(out)
    runner.train(dict(task="crawler3", learner="vpg-w", steps=300, trials=1, seed=3000, hparams={"alpha": 10.0},
                      workers=1, record=True), tmp_path / "alone")
    assert sorted(recorded[0]) == list(range(300)) and recorded[0] == _recorded_rewards(tmp_path / "alone")[0]
    four, six = sorted(recorded[4]), sorted(recorded[6])
    assert four == list(range(len(four))) and six == list(range(len(six))) and 5 < len(four) < len(six) < 100
    assert {t: recorded[0][t] for t in six} != recorded[6]  # three trials, not one recorded thrice


def _signal_in_the_last_rerun(monkeypatch) -> None:
    """SIGTERM at step 50 of the third train_chunk call: the last rerun of the diverging crawler3 run."""
    real, calls = loop.train_chunk, []

    def signalled(plan, index=0, run_dir=None, resume=False, progress=None, callbacks=(), catch_stop=None):
        calls.append(plan.chunks[index])
        more = [_SignalAt(signal.SIGTERM, 50)] if len(calls) == 3 else []
        return real(plan, index, run_dir, resume, progress, [*callbacks, *more], catch_stop)

    monkeypatch.setattr(loop, "train_chunk", signalled)


def test_a_resumed_recording_after_a_stopped_rerun_records_each_step_once(tmp_path, monkeypatch):
    """A stop signal in the rerun, then --resume: the first attempt resumes from its checkpoint (step 5) and
    its trial 4 stops again, then the rerun trains again; each records only the steps after those already
    recorded, so the run's files hold each step of trials 0 and 4 once (before, the steps from 5 to the
    stop were recorded twice), and the rewards of a run that was not interrupted."""
    config = dict(task="crawler3", learner="vpg-w", steps=300, trials=8, seed=3000, hparams={"alpha": 10.0},
                  workers=1, checkpoint_every=5, record=True, record_trials=[0, 4])
    runner.train(config, tmp_path / "whole")
    _signal_in_the_last_rerun(monkeypatch)
    with pytest.raises(Interrupted):
        runner.train(config, tmp_path / "run")
    monkeypatch.undo()
    runner.train(config, tmp_path / "run", resume=True)
    resumed, whole = _recorded_rewards(tmp_path / "run"), _recorded_rewards(tmp_path / "whole")
    assert sorted(resumed[0]) == list(range(300)) and resumed == whole and len(whole[4]) < 20


def test_a_signal_during_a_rerun_without_checkpoints_says_the_run_starts_over(tmp_path, monkeypatch, capsys):
    """Without --checkpoint-every there is no checkpoint to resume from when the stop comes in a rerun: the
    line says so (exit 128 + signal) instead of offering a --resume that would be refused."""
    _signal_in_the_last_rerun(monkeypatch)
    code = main(["train", "--task", "crawler3", "--learner", "vpg-w", "--steps", "300", "--trials", "8", "--seed",
                 "3000", "--set", "alpha=10", "--workers", "1", "--quiet", "--out", str(tmp_path / "run")])
    line = _one_line(capsys.readouterr().err)
    assert code == 128 + signal.SIGTERM and "no checkpoint was written" in line and "--resume" not in line


# ----------------------------------------------------------------------------- 4. physical validity
@pytest.mark.parametrize("kp,checkpoint_every", [("3000", 0), ("30", 2)])
def test_a_robot_that_tumbles_stops_with_exit_3_and_invalid_physics(tmp_path, kp, checkpoint_every):
    """timestep 0.1 s (2 substeps) with stiff servos: the issue's variant (kp 3000) sinks through the floor
    in its first step; kp 30 flips over a few steps later, after a checkpoint."""
    model = _variant_model(tmp_path, timestep="0.1", kp=kp)
    out = tmp_path / "run"
    done = _cli("--out", str(out), *CRAWLER, "--steps", "2000", "--workers", "1", "--set", f"model={model}",
                "--checkpoint-every", str(checkpoint_every))
    assert done.returncode == 3 and "Traceback" not in done.stderr
    result = json.loads((out / "result.json").read_text())
    stop = result["invalid_physics"]
    assert set(stop) == {"step", "trial", "reason"} and 1 <= stop["step"] < 2000 and stop["trial"] in (0, 1)
    assert "torso" in stop["reason"] and result["diverged"] is False
    assert all(np.isnan(v) for v in result["final_average_reward_per_trial"])
    if checkpoint_every:
        assert 0 < _checkpoint_step(out / "checkpoints" / "chunk-0.npz") < stop["step"]


@pytest.mark.parametrize("timestep,kp", [("0.01", "3"), ("0.1", "30")])
def test_the_dm_control_task_check_agrees_with_the_batched_check(tmp_path, timestep, kp):
    model = _variant_model(tmp_path, timestep=timestep, kp=kp)
    env = crawler.forward(model=model)
    env.reset()
    batch = crawler.CrawlerTrials([np.random.default_rng(0)], model=model)
    rng = np.random.default_rng(1)
    reasons = []
    for _ in range(40):
        u = rng.random(2)
        env.step(u)
        batch.step(u[None])
        np.testing.assert_array_equal(env.physics.data.qpos, batch.qpos[0])
        single = env.task.invalid_state(env.physics)
        batched = batch.check_valid()
        assert single == (None if batched is None else batched[1])
        reasons.append(single)
    assert any(reasons) == (kp == "30"), reasons  # the default model stays valid, the variant tumbles


# ----------------------------------------------------------------------------- 5. SIGTERM and SIGINT
@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    assert _train(out, *CRAWLER, "--steps", "1500", "--workers", "1") == 0
    return out


@pytest.mark.parametrize("signum,workers", [
    (signal.SIGTERM, 1), (signal.SIGINT, 2),
    pytest.param(signal.SIGTERM, 2, marks=pytest.mark.slow), pytest.param(signal.SIGINT, 1, marks=pytest.mark.slow),
], ids=["TERM-w1", "INT-w2", "TERM-w2", "INT-w1"])
@pytest.mark.heavy
def test_a_signal_checkpoints_and_resume_loses_no_work(tmp_path, uninterrupted, signum, workers):
    """A real signal to a real process (SIGTERM to it, as ``kill`` sends; SIGINT to its process group, as
    Ctrl-C does, so the workers get it too): exit 128 + signal, a checkpoint of every worker at the
    step the line names, and --resume ends with the uninterrupted run's bytes."""
    out = tmp_path / "run"
    args = [*CRAWLER, "--steps", "1500", "--workers", str(workers), "--checkpoint-every", "100"]
    proc = subprocess.Popen([*CLI, "train", "--quiet", "--out", str(out), *args, "--record"],
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    first = out / "checkpoints" / "chunk-0.npz"  # training is under way
    deadline = time.monotonic() + 60
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(np.random.default_rng().uniform(0.0, 0.2))
    if signum == signal.SIGINT:
        os.killpg(proc.pid, signum)
    else:
        proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err
    line = _one_line(err)
    assert f"stopped by {signal.Signals(signum).name} after step" in line and "--resume" in line
    step = int(line.split("after step ")[1].split(";")[0])
    steps = [_checkpoint_step(p) for p in sorted((out / "checkpoints").glob("chunk-*.npz"))]
    assert len(steps) == workers and min(steps) == step and 0 < step < 1500
    assert not (out / "result.json").exists()
    assert _train(out, *args, "--resume") == 0
    _assert_same_run(out, uninterrupted)


# ----------------------------------------------------------------------------- 6. a worker killed
@pytest.mark.heavy
def test_a_killed_worker_ends_the_run_with_its_checkpoints_and_resume_loses_no_work(tmp_path):
    """SIGKILL to one worker process (as the out-of-memory killer sends): the run ends at once with one
    line naming the trials and exit 75, the other worker checkpoints and stops, and --resume ends with the
    uninterrupted run's bytes. (A multiprocessing.Pool would wait for ever for the lost task.)"""
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "run"
    args = [*CRAWLER, "--steps", "8000", "--workers", "2", "--checkpoint-every", "100"]
    assert _train(tmp_path / "uninterrupted", *args[:-4], "--workers", "1") == 0
    proc = subprocess.Popen([*CLI, "train", "--quiet", "--out", str(out), *args, "--record"],
                            stderr=subprocess.PIPE, text=True)
    checkpoints = [out / "checkpoints" / f"chunk-{c}.npz" for c in (0, 1)]
    deadline = time.monotonic() + 60
    while not all(p.exists() for p in checkpoints) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    workers = psutil.Process(proc.pid).children()  # forked: a fresh CLI process runs no other thread
    assert len(workers) == 2 and proc.poll() is None
    workers[0].send_signal(signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=60)
    finally:  # a run that hangs (as under multiprocessing.Pool) is not left behind
        for process in [proc, *workers]:
            if process.poll() is None if process is proc else process.is_running():
                process.kill()
    assert proc.returncode == 75, err
    line = _one_line(err)
    assert "ended without its result (killed by SIGKILL" in line and "--resume" in line
    assert "trials 0–0" not in line and ("trial 0 " in line or "trial 1 " in line)
    steps = [_checkpoint_step(p) for p in checkpoints]
    assert all(0 < s < 8000 for s in steps) and not (out / "result.json").exists()
    assert not any(w.is_running() and w.status() != psutil.STATUS_ZOMBIE for w in workers)
    assert _train(out, *args, "--resume") == 0
    _assert_same_run(out, tmp_path / "uninterrupted")


def test_a_killed_worker_of_a_run_without_a_directory_raises_at_once():
    """Through the Python API, no run directory: nothing to checkpoint, so the other worker is ended and
    WorkerDied names the lost trials (a long run: without the fix it would train to its end or hang)."""
    import multiprocessing
    import threading

    config = runner.RunConfig(task="lqr", learner="npg-w", steps=5_000_000, trials=4, seed=1, workers=2)

    def kill_one():
        deadline = time.monotonic() + 30
        while len(multiprocessing.active_children()) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(sorted(multiprocessing.active_children(), key=lambda p: p.name)[-1].pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_one)
    started = time.monotonic()
    killer.start()
    with pytest.raises(runner.WorkerDied, match=r"trials 2–3 ended without its result \(killed by SIGKILL.*"
                                                r"nothing was checkpointed"):
        runner.train_all(config)
    killer.join()
    assert time.monotonic() - started < 60 and multiprocessing.active_children() == []


def test_a_pool_started_beside_another_thread_uses_the_forkserver_and_gives_the_same_bytes():
    """Another thread in the parent (forking could copy a lock it holds, held): the workers start from a
    forkserver, a task registered at run time still works in them, and the result is that of one worker."""
    import tasks
    import threading

    name = "lqr-copy-for-pool-test"
    if name not in tasks.names():
        lqr = tasks.get("lqr")
        tasks.register(name, tasks.TaskSpec(environment=lqr.environment, trials=lqr.trials, controller=lqr.controller,
                                            options=lqr.options, greedy_steps=50))
    done = threading.Event()
    waiting = threading.Thread(target=done.wait, name="waits-for-the-test")
    waiting.start()
    try:
        config = {"task": name, "learner": "npg-w", "steps": 300, "trials": 3, "seed": 5}
        assert pool.start_method(runner.Plan.resolve(runner.RunConfig(**config, workers=2))) == "forkserver"
        one, two = (runner.train_all(runner.RunConfig(**config, workers=w)) for w in (1, 2))
    finally:
        done.set()
        waiting.join()
    for key in ("window_reward", "param_path", "scale_path", "final_average_reward", "final_mean_params",
                "greedy_average_reward"):
        assert one[key].dtype == two[key].dtype and one[key].tobytes() == two[key].tobytes(), key
