"""Run directories safe to share and to race: no code from disk, one writer per directory.

Real processes: a planted pickle in every learner's checkpoint, two trains on one directory, a resume
racing a running train, a lock left by kill -9, two sweep drivers, files a worker sends back.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from npgpe.algorithms.registry import learner_names
from npgpe.cli import main
from npgpe.training import rundir, writer_lock
from npgpe.training.config import RunConfig

CLI = [sys.executable, "-m", "npgpe.cli"]
LONG_LQR = ["--task", "lqr", "--learner", "npg-w", "--trials", "1", "--seed", "4", "--steps", "400000",
            "--checkpoint-every", "2000", "--workers", "1"]


class _Opens:
    """A pickle payload: unpickling it creates a file."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def _one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- 1. no code from disk
@pytest.mark.parametrize("learner", learner_names(aliases=False))
def test_a_pickle_planted_in_a_checkpoint_runs_nothing_and_the_resume_is_one_line(tmp_path, capsys, learner):
    """Every learner's checkpoint: its byte rows (pycma's state) get a pickle that would create a file, the
    others an object array holding it; the resume is refused (exit 2, one line) and no file appears."""
    out, marker = tmp_path / "run", tmp_path / "created-by-the-payload"
    args = ["train", "--task", "lqr", "--learner", learner, "--trials", "1", "--seed", "1", "--quiet",
            "--out", str(out), "--checkpoint-every", "100", "--window", "50"]
    assert main([*args, "--steps", "200"]) == 0
    path = out / "checkpoints" / "chunk-0.npz"
    with np.load(path, allow_pickle=False) as saved:
        arrays = {key: saved[key] for key in saved.files}
    payload = np.frombuffer(pickle.dumps(_Opens(marker)), dtype=np.uint8)
    byte_rows = [key for key in arrays if key.startswith("learner/") and arrays[key].dtype == np.uint8]
    assert bool(byte_rows) == (learner in ("cma-es", "sep-cma-es"))  # no other learner keeps bytes
    for key in byte_rows:
        arrays[key] = payload[None].copy()
        arrays[key + "_length"] = np.array([payload.size])
    if not byte_rows:
        first = next(key for key in arrays if key.startswith("learner/"))
        arrays[first] = np.array([_Opens(marker)], dtype=object)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    (out / "result.json").unlink()
    capsys.readouterr()
    assert main([*args, "--steps", "400", "--resume"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "chunk-0.npz" in line or "strategy" in line, line
    assert not marker.exists()


@pytest.mark.heavy
def test_a_planted_pycma_state_resumed_by_a_real_process_runs_nothing(tmp_path):
    out, marker = tmp_path / "run", tmp_path / "created-by-the-payload"
    args = [*CLI, "train", "--task", "lqr", "--learner", "cma-es", "--trials", "2", "--seed", "1", "--quiet",
            "--out", str(out), "--checkpoint-every", "100", "--window", "50", "--workers", "1"]
    assert subprocess.run([*args, "--steps", "200"], capture_output=True).returncode == 0
    path = out / "checkpoints" / "chunk-0.npz"
    with np.load(path, allow_pickle=False) as saved:
        arrays = {key: saved[key] for key in saved.files}
    payload = np.frombuffer(pickle.dumps(_Opens(marker)), dtype=np.uint8)
    rows = np.zeros((2, max(payload.size, arrays["learner/strategy_arrays"].shape[1])), dtype=np.uint8)
    rows[:, :payload.size] = payload
    arrays["learner/strategy_arrays"], arrays["learner/strategy_arrays_length"] = rows, np.array([payload.size] * 2)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    (out / "result.json").unlink()
    done = subprocess.run([*args, "--steps", "400", "--resume"], capture_output=True, text=True)
    assert done.returncode == 2 and not marker.exists()
    assert "strategy of trial 0 cannot be read" in _one_line(done.stderr)


# ----------------------------------------------------------------------------- 2. one writer
def _start_long_train(out: Path, *extra: str) -> subprocess.Popen:
    """A long LQR run in a real process, returned once it holds its directory's lock and has checkpointed."""
    proc = subprocess.Popen([*CLI, "train", "--quiet", "--out", str(out), *LONG_LQR, *extra],
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None and not (
            (out / "checkpoints" / "chunk-0.npz").exists() and f'"pid": {proc.pid}' in _lock_text(out)):
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read()
    return proc


def _lock_text(out: Path) -> str:
    try:
        return (out / writer_lock.LOCK_FILE).read_text()
    except OSError:
        return ""


def _stop(proc: subprocess.Popen, sig=signal.SIGKILL) -> None:
    proc.send_signal(sig)
    proc.communicate(timeout=60)


@pytest.mark.parametrize("second", [["--force"], ["--resume"], ["--seed", "5", "--force"]],
                         ids=["force", "resume", "another-run-forced"])
@pytest.mark.heavy
def test_a_second_writer_of_a_running_run_is_refused_and_changes_nothing(tmp_path, capsys, second):
    out = tmp_path / "run"
    first = _start_long_train(out)
    try:
        args = LONG_LQR.copy()
        if "--seed" in second:
            args[args.index("--seed") + 1] = second[1]
        before = {k: v for k, v in _snapshot(out).items() if not k.startswith("checkpoints")}
        capsys.readouterr()
        assert main(["train", "--quiet", "--out", str(out), *args, second[-1]]) == 2
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"error: {out} is being written by pid {first.pid} (") and "started" in line, line
        assert "-m npgpe.cli train, started" in line and sys.executable not in line, line  # the command, no paths
        after = {k: v for k, v in _snapshot(out).items() if not k.startswith("checkpoints")}
        assert after == before  # the first run's files (its checkpoints go on being written by it)
        assert first.poll() is None
    finally:
        _stop(first)


@pytest.mark.heavy
def test_a_lock_left_by_kill_9_is_taken_over_and_the_run_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    first = _start_long_train(out, "--steps", "20000")
    _stop(first)  # SIGKILL: the lock file still names it
    assert f'"pid": {first.pid}' in _lock_text(out)
    assert not (out / "result.json").exists()
    args = [a if a != "400000" else "20000" for a in LONG_LQR]
    assert main(["train", "--quiet", "--out", str(out), *args, "--resume"]) == 0
    assert json.loads((out / "result.json").read_text())["steps"] == 20000
    assert _lock_text(out) == ""  # free: names no one


@pytest.mark.heavy
def test_two_trains_started_together_on_a_fresh_directory_leave_one_run(tmp_path):
    out = tmp_path / "run"
    args = [*CLI, "train", "--quiet", "--out", str(out), "--task", "lqr", "--learner", "npg-w", "--steps", "3000",
            "--trials", "1"]
    procs = [subprocess.Popen([*args, "--seed", str(seed)], stderr=subprocess.PIPE, text=True) for seed in (1, 2)]
    done = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in done)
    assert codes == [0, 2], done
    refused = next(err for code, err in done if code == 2)
    assert "is being written by pid" in refused or "exists" in refused, refused
    winner = next(seed for (code, _), seed in zip(done, (1, 2)) if code == 0)
    assert json.loads((out / "result.json").read_text())["seed"] == winner


# ----------------------------------------------------------------------------- 3. --force
def test_force_keeps_the_previous_run_until_the_new_one_has_written_its_config(tmp_path, monkeypatch):
    out = tmp_path / "run"
    assert main(["train", "--quiet", "--out", str(out), "--task", "lqr", "--learner", "npg-w", "--steps", "300"]) == 0
    before = {k: v for k, v in _snapshot(out).items() if k != writer_lock.LOCK_FILE}

    def failing_config(path, config, ran_with=None):
        assert not (path / "result.json").exists() and (path / rundir.STASH / "result.json").exists()
        raise OSError(28, "No space left on device", str(path / "config.json"))

    monkeypatch.setattr(rundir, "write_config", failing_config)
    assert main(["train", "--quiet", "--out", str(out), "--task", "lqr", "--learner", "vpg-u", "--steps", "300",
                 "--force"]) == 74
    assert {k: v for k, v in _snapshot(out).items() if k != writer_lock.LOCK_FILE} == before  # put back whole
    monkeypatch.undo()
    assert main(["train", "--quiet", "--out", str(out), "--task", "lqr", "--learner", "vpg-u", "--steps", "300",
                 "--force"]) == 0
    assert json.loads((out / "result.json").read_text())["learner"] == "vpg-u"
    assert not (out / rundir.STASH).exists()


@pytest.mark.parametrize("new_config_written", [False, True])
def test_a_replacement_cut_short_is_settled_by_the_next_one(tmp_path, new_config_written):
    """kill -9 between moving the old run aside and deleting it: the next --force puts the old run back
    if the new one had not written its config, else drops it, before replacing what is there."""
    out = tmp_path / "run"
    (out / rundir.STASH / "checkpoints").mkdir(parents=True)
    (out / rundir.STASH / "result.json").write_text("{}")
    if new_config_written:
        (out / "config.json").write_text("{}")
    with rundir.replacing(out):
        moved = sorted(p.name for p in (out / rundir.STASH).iterdir())
        assert moved == (["config.json"] if new_config_written else ["checkpoints", "result.json"])
        raise_nothing = True
    assert raise_nothing and not (out / rundir.STASH).exists()


# ----------------------------------------------------------------------------- 4. sweeps and benches
def test_a_second_sweep_driver_on_one_out_is_refused(tmp_path, capsys):
    out = tmp_path / "sweep"
    first = subprocess.Popen([*CLI, "sweep", "--quiet", "--out", str(out), "--task", "lqr", "--learner", "npg-w",
                              "--steps", "400000", "--trials", "1", "--seeds", "0", "--num-cpus", "1"],
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and first.poll() is None and f'"pid": {first.pid}' not in _lock_text(out):
            time.sleep(0.05)
        assert first.poll() is None, first.stderr.read()
        for argv in (["sweep", "--quiet", "--out", str(out), "--task", "lqr", "--learner", "npg-w", "--steps",
                      "400000", "--trials", "1", "--seeds", "0"],
                     ["bench", "--quiet", "--out", str(out), "--tasks", "lqr", "--methods", "npg-w", "--budget",
                      "1000", "--seeds", "1"]):
            capsys.readouterr()
            assert main(argv) == 2
            line = _one_line(capsys.readouterr().err)
            assert f"is being written by pid {first.pid}" in line, line
    finally:
        _stop(first, signal.SIGTERM)


def _cell_files(tmp_path: Path) -> tuple[RunConfig, dict[str, bytes]]:
    config = RunConfig(task="lqr", learner="npg-w", steps=400, trials=2, seed=0, checkpoint_every=200, workers=1)
    from npgpe.training import train

    train(config, tmp_path / "cell")
    return config, rundir.run_files_of(tmp_path / "cell")


def test_files_a_worker_sends_back_are_checked_before_they_are_written(tmp_path):
    from npgpe.experiments import sweep

    config, files = _cell_files(tmp_path)
    rundir.check_run_files(files, config)  # what train writes passes
    assert writer_lock.LOCK_FILE not in files and "checkpoints/chunk-0.npz" in files  # the run's files, not its lock
    arrays = dict(np.load(tmp_path / "cell" / "curves.npz"))
    with_pickle = dict(arrays, window_reward=np.array([_Opens(tmp_path / "x")], dtype=object))
    short = dict(arrays, final_mean_params=arrays["final_mean_params"][:1])

    def npz(payload) -> bytes:
        import io

        buffer = io.BytesIO()
        np.savez(buffer, **payload)
        return buffer.getvalue()

    other = json.loads(files["config.json"])
    other["config"]["seed"] = 9
    for changed, named in (({"../../escaped.json": b"{}"}, "escaped.json"),
                           ({"curves.npz": npz(with_pickle)}, "curves.npz is not an archive of plain arrays"),
                           ({"curves.npz": npz(short)}, "final_mean_params"),
                           ({"result.json": pickle.dumps(_Opens(tmp_path / "x"))}, "result.json is not JSON"),
                           ({"config.json": json.dumps(other).encode()}, "another run's config"),
                           ({"learning_curve.png": b"GIF89a"}, "not a png")):
        bad = {**files, **changed}
        with pytest.raises(ValueError, match=named):
            rundir.check_run_files(bad, config)
        cells = tmp_path / "cells"
        cells.mkdir(exist_ok=True)
        row = sweep._arrived_cell(cells, config, [], {"result": {"steps": 400}, "files": bad})
        assert row["status"] == "failed" and "not written" in row["reason"]
        assert not any(cells.iterdir()) and not (tmp_path / "x").exists() and not (tmp_path / "escaped.json").exists()


# ----------------------------------------------------------------------------- 3. crafted files and links
def _small_run(tmp_path: Path, capsys, learner: str = "npg-w") -> tuple[Path, list[str]]:
    """A finished 200-step LQR run with a checkpoint at step 200; the args that resume it to 400."""
    out = tmp_path / "run"
    args = ["train", "--task", "lqr", "--learner", learner, "--trials", "1", "--seed", "1", "--quiet",
            "--out", str(out), "--checkpoint-every", "100", "--window", "50", "--workers", "1"]
    assert main([*args, "--steps", "200"]) == 0
    capsys.readouterr()
    return out, [*args, "--steps", "400", "--resume"]


def _rewrite(path: Path, **changes) -> None:
    with np.load(path, allow_pickle=False) as saved:
        arrays = {key: saved[key] for key in saved.files}
    arrays.update(changes)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _refused(capsys, args, *expected: str) -> str:
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert all(text in line for text in expected), line
    return line


@pytest.mark.parametrize("where", ["lock", "result.json.tmp", "checkpoint tmp"])
def test_a_link_planted_in_a_run_directory_is_never_written_through(tmp_path, capsys, where):
    out, resume = _small_run(tmp_path, capsys)
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    link = {"lock": out / writer_lock.LOCK_FILE, "result.json.tmp": out / "result.json.tmp",
            "checkpoint tmp": out / "checkpoints" / "chunk-0.npz.tmp"}[where]
    link.unlink(missing_ok=True)
    link.symlink_to(victim)
    if where == "lock":  # refused: a lock that is not a regular file
        _refused(capsys, resume, ".writer.lock", "not a regular file")
    else:  # the link is replaced by the run's own file
        assert main(resume) == 0
        assert not (out / "result.json").is_symlink() and json.loads((out / "result.json").read_text())["steps"] == 400
    assert victim.read_text() == "precious\n"


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_a_lock_that_is_a_fifo_or_a_directory_is_one_line_not_a_hang(tmp_path, capsys, kind):
    out, resume = _small_run(tmp_path, capsys)
    lock = out / writer_lock.LOCK_FILE
    lock.unlink()
    os.mkfifo(lock) if kind == "fifo" else lock.mkdir()
    before = _snapshot(out)
    _refused(capsys, resume, ".writer.lock", "not a regular file")
    assert _snapshot(out) == before


def test_the_holder_named_in_a_busy_message_cannot_inject_lines_or_escapes(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    lock = out / writer_lock.LOCK_FILE
    lock.write_text(json.dumps({"pid": 1, "command": "x\nTraceback (most recent call last):\x1b[31m",
                                "started": "s", "host": "h"}))
    holder = subprocess.Popen(["flock", "-x", str(lock), "sleep", "30"])
    try:
        time.sleep(0.5)
        done = subprocess.run([*CLI, "train", "--task", "lqr", "--learner", "npg-w", "--steps", "100", "--quiet",
                               "--out", str(out), "--force"], capture_output=True, text=True, timeout=120)
    finally:
        holder.kill()
        holder.wait()
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "\x1b" not in done.stderr, done.stderr
    assert "is being written by pid 1" in done.stderr


def test_a_checkpoint_that_nests_too_deep_or_declares_terabytes_is_one_line(tmp_path, capsys):
    out, resume = _small_run(tmp_path, capsys)
    path = out / "checkpoints" / "chunk-0.npz"
    original = path.read_bytes()
    _rewrite(path, config=np.array("[" * 100_000 + "]" * 100_000))
    _refused(capsys, resume, "chunk-0.npz", "unreadable config")
    path.write_bytes(original)
    _rewrite(path, rngs=np.array("[" * 100_000 + "]" * 100_000))
    _refused(capsys, resume, "chunk-0.npz", "nests too deep")
    path.write_bytes(original)
    _rewrite(path, step=np.array(10**18))  # once: a search for the steps to extend to that never ended
    _refused(capsys, resume, "chunk-0.npz", "outside its run's 0..200")
    # a member whose header declares 10¹² float64 in a few bytes
    import io
    import zipfile

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    with zipfile.ZipFile(io.BytesIO(original)) as source, zipfile.ZipFile(path, "w") as target:
        for info in source.infolist():
            target.writestr(info, source.read(info))
        target.writestr("huge.npy", header.getvalue() + b"\0" * 64)
    _refused(capsys, resume, "huge.npy", "declares shape (1000000000000,)")
    for crafted in ("fifo", "device"):
        path.unlink()
        os.mkfifo(path) if crafted == "fifo" else path.symlink_to("/dev/zero")
        _refused(capsys, resume, "chunk-0.npz", "not a regular file")


@pytest.mark.parametrize("config, expected", [
    ([1], "cannot read"), ({"steps": "200"}, "steps must be a positive integer"),
    ("[" * 100_000 + "]" * 100_000, "nests too deep")])
def test_a_config_json_of_the_wrong_shape_is_one_line(tmp_path, capsys, config, expected):
    out, resume = _small_run(tmp_path, capsys)
    path = out / rundir.CONFIG
    stored = json.loads(path.read_text())
    if isinstance(config, dict):
        stored["config"].update(config)
        path.write_text(json.dumps(stored))
    elif isinstance(config, str):
        path.write_text('{"config": ' + config + "}")
    else:
        stored["config"] = config
        path.write_text(json.dumps(stored))
    before = _snapshot(out)
    _refused(capsys, resume, "config.json", expected)
    assert _snapshot(out) == before


def test_a_pycma_state_with_nan_or_a_shadowed_method_is_refused_before_it_runs(tmp_path, capsys):
    out, resume = _small_run(tmp_path, capsys, "cma-es")
    path = out / "checkpoints" / "chunk-0.npz"
    original = path.read_bytes()
    with np.load(path, allow_pickle=False) as saved:
        text = saved["learner/strategy"][0, :int(saved["learner/strategy_length"][0])].tobytes()
    tree = json.loads(text)

    def planted(attribute, value):
        node = json.loads(json.dumps(tree))
        node["attributes"] = [pair for pair in node["attributes"] if pair[0] != attribute] + [[attribute, value]]
        data = json.dumps(node, separators=(",", ":")).encode()
        path.write_bytes(original)
        _rewrite(path, **{"learner/strategy": np.frombuffer(data, np.uint8)[None].copy(),
                          "learner/strategy_length": np.array([len(data)])})

    planted("sigma", {"float": "nan"})
    _refused(capsys, resume, "sigma is nan")
    planted("ask", {"function": "numpy.linalg:eigh"})
    _refused(capsys, resume, "would shadow the method")


@pytest.mark.heavy
def test_pycma_checkpoints_are_the_same_bytes_from_two_processes(tmp_path):
    """pycma keys its archives by Python's salted hash: written by rank, the bytes do not depend on it."""
    runs = []
    for name, salt in (("a", "1"), ("b", "2")):
        out = tmp_path / name
        done = subprocess.run([*CLI, "train", "--task", "lqr", "--learner", "cma-es", "--trials", "1", "--seed", "3",
                               "--steps", "300", "--checkpoint-every", "150", "--window", "50", "--workers", "1",
                               "--quiet", "--out", str(out)], capture_output=True, text=True, timeout=300,
                              env={**os.environ, "PYTHONHASHSEED": salt})
        assert done.returncode == 0, done.stderr
        with np.load(out / "checkpoints" / "chunk-0.npz", allow_pickle=False) as saved:
            runs.append({key: saved[key] for key in saved.files})
    a, b = runs
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[key], b[key]) for key in a), [key for key in a if not np.array_equal(a[key], b[key])]


@pytest.mark.parametrize("folder", [rundir.CHECKPOINTS, rundir.STASH])
def test_a_folder_of_the_run_planted_as_a_link_sends_nothing_outside(tmp_path, capsys, folder):
    out, resume = _small_run(tmp_path, capsys)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    if folder == rundir.CHECKPOINTS:
        for path in (out / folder).iterdir():
            os.replace(path, elsewhere / path.name)
        (out / folder).rmdir()
    (out / folder).symlink_to(elsewhere)
    before = _snapshot(elsewhere)
    args = resume if folder == rundir.CHECKPOINTS else [a for a in resume if a != "--resume"] + ["--force"]
    _refused(capsys, args, f"{folder} is a symbolic link")
    assert _snapshot(elsewhere) == before


def test_a_resume_with_nothing_left_to_train_reports_no_throughput(tmp_path, capsys):
    """Its outputs lost after the last checkpoint, a run resumes only to write them: the rate counts the
    steps this process trained (none), not the run's (once 10¹² trial-steps/s)."""
    out, resume = _small_run(tmp_path, capsys)
    first = json.loads((out / "result.json").read_text())
    assert 0 < first["trial_steps_per_second"] < 1e8
    (out / "result.json").unlink()
    args = [a if a != "400" else "200" for a in resume]
    assert main(args) == 0
    again = json.loads((out / "result.json").read_text())
    assert again["trial_steps_per_second"] == 0.0
    assert again["final_average_reward_per_trial"] == first["final_average_reward_per_trial"]
