"""The ``npgpe`` command line: bad input, determinism across workers, exact resume after kill -9."""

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

from npgpe.cli import main

CLI = [sys.executable, "-m", "npgpe.cli"]
LEARNING_KEYS = ("final_average_reward", "final_average_reward_per_trial", "greedy_average_reward",
                 "greedy_average_reward_per_trial", "final_mean_params", "diverged", "hparams")


def _train(tmp_path: Path, name: str, *extra: str) -> Path:
    out = tmp_path / name
    code = main(["train", "--out", str(out), "--quiet", *extra])
    assert code == 0
    return out


def _assert_same_run(a: Path, b: Path) -> None:
    ra, rb = (json.loads((d / "result.json").read_text()) for d in (a, b))
    for key in LEARNING_KEYS:
        assert ra[key] == rb[key], key
    with np.load(a / "curves.npz") as ca, np.load(b / "curves.npz") as cb:
        assert ca.files == cb.files
        for key in ca.files:
            assert np.array_equal(ca[key], cb[key]), key


BAD_INPUTS = [
    (["--task", "walker", "--learner", "npgpe", "--steps", "10"], "walker"),
    (["--task", "lqr", "--learner", "ppo", "--steps", "10"], "ppo"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "0"], "0"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "ten"], "ten"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--trials", "-3"], "-3"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--set", "alpha=NaN"], "alpha"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--set", "alpha=-0.1"], "alpha"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--set", "alpha=inf"], "alpha"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--set", "beta=1.5"], "beta"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--set", "no_such_key=1"], "no_such_key"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--set", "alpha"], "KEY=VALUE"),
    (["--task", "lqr", "--learner", "npgpe", "--steps", "10", "--trials", "2", "--record-trials", "5"], "5"),
    (["--task", "crawler", "--learner", "npgpe", "--steps", "10", "--set", "model=/no/such/file.xml"], "file.xml"),
]


def assert_refused(argv: list[str], out: Path, named: str, capsys) -> None:
    """``npgpe ARGV`` exits 2 with one line naming ``named``, no traceback, and writes nothing at ``out``."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and named in err and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv,named", BAD_INPUTS, ids=[" ".join(a[-2:]) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, named):
    out = tmp_path / "run"
    assert_refused(["train", "--out", str(out), "--quiet", *argv], out, named, capsys)


def test_malformed_model_file(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><geom type='nonsense'/></worldbody>")
    assert main(["train", "--task", "crawler", "--learner", "npgpe", "--steps", "5", "--quiet",
                 "--out", str(tmp_path / "run"), "--set", f"model={bad}"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "bad.xml" in err


def test_existing_run_is_not_touched(tmp_path, capsys):
    out = _train(tmp_path, "run", "--task", "lqr", "--learner", "npgpe", "--steps", "50")
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert main(["train", "--task", "lqr", "--learner", "vpg-u", "--steps", "50", "--quiet", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["train", "--task", "lqr", "--learner", "npgpe", "--steps", "50", "--quiet", "--out", str(out),
                 "--resume"]) == 0  # finished: nothing to do
    assert "already finished" in capsys.readouterr().out
    (out / "result.json").unlink()  # as if killed before the end, with no checkpoint to continue from
    shutil.rmtree(out / "checkpoints")
    assert main(["train", "--task", "lqr", "--learner", "npgpe", "--steps", "50", "--quiet", "--out", str(out),
                 "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    before.pop("result.json")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    assert main(["train", "--task", "lqr", "--learner", "npgpe", "--steps", "5", "--quiet",
                 "--out", str(blocker / "sub")]) == 2
    assert blocker.read_text() == "keep me"
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_replay_bad_paths(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "missing")]) == 2
    text = tmp_path / "notes.txt"
    text.write_text("x")
    assert main(["replay", str(text)]) == 2
    assert main(["replay", str(tmp_path)]) == 2  # a directory without recordings
    assert len(capsys.readouterr().err.strip().splitlines()) == 3


def test_replay_of_a_damaged_recording_is_one_line_and_status_2(tmp_path, capsys):
    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "20", "--record")
    whole = (out / "run.rrd").read_bytes()
    damaged = {"truncated.rrd": whole[:len(whole) * 3 // 4], "empty.rrd": b"", "foreign.rrd": b"garbage\n",
               "header.rrd": whole[:4] + b"\xff" * 8}
    for name, content in damaged.items():
        (tmp_path / name).write_bytes(content)
        assert main(["replay", str(tmp_path / name), "--screenshot", str(tmp_path / "shot.png")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and name in err[0] and "not a readable rerun recording" in err[0], err
        assert "Vulkan" not in err[0] and not (tmp_path / "shot.png").exists()


def test_no_traceback_from_a_real_process(tmp_path):
    done = subprocess.run([*CLI, "train", "--task", "lqr", "--learner", "npgpe", "--steps", "10",
                           "--set", "alpha=-1", "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert done.returncode == 2 and "Traceback" not in done.stderr and "alpha" in done.stderr


def test_result_fields_and_outputs(tmp_path):
    out = _train(tmp_path, "run", "--task", "lqr", "--learner", "npgpe", "--steps", "400", "--trials", "3",
                 "--workers", "1")
    result = json.loads((out / "result.json").read_text())
    for key in ("task", "learner", "steps", "trials", "seed", "final_average_reward",
                "final_average_reward_per_trial", "greedy_average_reward", "final_mean_params",
                "wall_seconds", "trial_steps_per_second", "diverged", "versions"):
        assert key in result, key
    assert set(result["versions"]) == {"mujoco", "dm_control", "rerun-sdk", "numpy", "npgpe", "kernels"}
    assert len(result["final_average_reward_per_trial"]) == 3
    assert result["final_average_reward"] == pytest.approx(np.mean(result["final_average_reward_per_trial"]))
    with np.load(out / "curves.npz") as curves:
        assert curves["window_reward"].shape == (3, 100)
        assert curves["param_path"].shape == (3, 100, 1)
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((out / "config.json").read_text())["config"]
    assert config["learner"] == "npgpe" and config["steps"] == 400


def test_a_run_written_with_the_old_key_agent_resumes_and_the_flag_agent_still_works(tmp_path):
    """config.json and checkpoints written before ``agent`` became ``learner`` load and extend; --agent
    is the flag's old name."""
    args = ["--task", "lqr", "--agent", "npg-w", "--trials", "2", "--seed", "3", "--workers", "1", "--window", "10"]
    reference = _train(tmp_path, "whole", *args, "--steps", "400")
    out = _train(tmp_path, "old", *args, "--steps", "200", "--checkpoint-every", "100")
    stored = json.loads((out / "config.json").read_text())
    stored["config"]["agent"] = stored["config"].pop("learner")
    (out / "config.json").write_text(json.dumps(stored))
    from npgpe.training import load_run

    assert load_run(out).config.learner == "npg-w"
    _train(tmp_path, "old", *args, "--steps", "400", "--resume")
    with np.load(out / "curves.npz") as a, np.load(reference / "curves.npz") as b:
        assert np.array_equal(a["window_reward"], b["window_reward"])


@pytest.mark.parametrize("task", ["lqr", "crawler"])
def test_workers_give_identical_results(tmp_path, task):
    args = ["--task", task, "--learner", "npgpe", "--steps", "300", "--trials", "3", "--seed", "7"]
    one = _train(tmp_path, "w1", *args, "--workers", "1")
    two = _train(tmp_path, "w2", *args, "--workers", "2")
    _assert_same_run(one, two)


@pytest.mark.heavy
def test_resume_after_kill_equals_uninterrupted_run(tmp_path):
    args = ["train", "--task", "crawler", "--learner", "npgpe", "--steps", "3000", "--trials", "2", "--seed", "3",
            "--workers", "1", "--checkpoint-every", "250", "--quiet"]
    reference = _train(tmp_path, "reference", *args[1:])
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*CLI, *args, "--out", str(killed)])
    checkpoint = killed / "checkpoints" / "chunk-0.npz"
    deadline = time.monotonic() + 120
    while not checkpoint.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(np.random.default_rng().uniform(0.0, 0.5))  # kill at a random later step
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert checkpoint.exists() and not (killed / "result.json").exists()
    assert main([*args, "--out", str(killed), "--resume"]) == 0
    _assert_same_run(reference, killed)


def test_train_record_reads_back(tmp_path):
    from rerun.chunk import RrdReader
    from test_recording import read_rrd, scalars

    from tasks import crawler

    out = _train(tmp_path, "rec", "--task", "crawler", "--learner", "npgpe", "--steps", "100", "--trials", "3",
                 "--record", "--record-trials", "0,2", "--record-every", "1", "--workers", "2")
    model = crawler.load_model()
    static, temporal = read_rrd(out / "run.rrd")
    reader = RrdReader(out / "run.rrd")
    assert len(reader.blueprints()) == 1
    [entry] = reader.recordings()
    assert entry.application_id == "npgpe"
    bodies = {model.body(b).name for b in range(1, model.nbody)}
    with np.load(out / "curves.npz") as curves:
        window_reward = curves["window_reward"]  # one step per window here
    for trial in (0, 2):
        base = f"/trial/{trial}"
        assert {e.rsplit("/", 1)[1] for e in temporal if e.startswith(f"{base}/robot/")} == bodies
        assert temporal[f"{base}/joints/angle"]["step"] == list(range(100))
        assert scalars(temporal[f"{base}/theta"]).shape == (100, 27)  # d = n(n+3)/2, n = 6
        assert scalars(temporal[f"{base}/controller/weight"]).shape == (100, 6)
        np.testing.assert_array_equal(scalars(temporal[f"{base}/reward"])[:, 0], window_reward[trial])
        theta = scalars(temporal[f"{base}/theta"])  # [w (6), upper entries of C row by row (21)]
        chol = np.zeros((100, 6, 6))
        chol[:, np.triu_indices(6)[0], np.triu_indices(6)[1]] = theta[:, 6:]
        expected = np.sqrt(np.einsum("tij,tij->tj", chol, chol))  # √diag CᵀC, the column norms of C
        np.testing.assert_allclose(scalars(temporal[f"{base}/exploration"]), expected, rtol=1e-12)
    assert not any(e.startswith("/trial/1/") for e in temporal)
    geoms = {(model.body(int(model.geom_bodyid[g])).name, model.geom(g).name) for g in range(model.ngeom)}
    for trial in (0, 2):  # every geom of a moving body is a static shape under that body's entity
        shown = {tuple(e.split("/")[-2:]) for e in static if e.startswith(f"/trial/{trial}/robot/")}
        assert shown == {g for g in geoms if g[0] != "world"}
    world = {e for e in static if e.startswith("/world/")}
    assert {e.split("/")[-1] for e in world if not e.endswith("/grid")} == {n for b, n in geoms if b == "world"}
    planes = {model.geom(g).name for g in range(model.ngeom) if model.geom_type[g] == 0}
    assert {e.split("/")[-2] for e in world if e.endswith("/grid")} == planes  # the floor's grid lines


def test_resumed_recording_continues_the_same_recording(tmp_path):
    from rerun.chunk import RrdReader
    from test_recording import read_rrd

    args = ["--task", "lqr", "--learner", "npg-u", "--record", "--checkpoint-every", "50", "--workers", "1"]
    out = _train(tmp_path, "rec", *args, "--steps", "100")
    assert main(["train", "--out", str(out), "--quiet", "--resume", *args, "--steps", "120"]) == 0  # extended
    first, second = out / "run.rrd", out / "run-1.rrd"
    ids = {r.recording_id for f in (first, second) for r in RrdReader(f).recordings()}
    assert len(ids) == 1
    assert read_rrd(second)[1]["/trial/0/reward"]["step"] == list(range(100, 120))


def test_replay_viewer_failure_is_one_line(tmp_path, capsys, monkeypatch):
    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "20", "--record")
    broken = tmp_path / "broken-viewer"  # a viewer that fails as one without a Vulkan driver does
    broken.write_text("#!/bin/sh\necho 'no suitable adapter found' >&2\nexit 1\n")
    broken.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(broken))
    assert main(["replay", str(out), "--screenshot", str(tmp_path / "shot.png")]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Vulkan" in err


def _free_ports(n: int) -> list[int]:
    import socket

    probes = [socket.socket() for _ in range(n)]
    for probe in probes:
        probe.bind(("127.0.0.1", 0))
    ports = [probe.getsockname()[1] for probe in probes]
    for probe in probes:
        probe.close()
    return ports


@pytest.mark.parametrize("extra, named", [
    (["--bind", "example.org"], "--bind"),
    (["--bind", "10.255.255.254"], "10.255.255.254"),  # not an address of this machine
    (["--web", "--web-port", "70000"], "--web-port"),
    (["--grpc-port", "0x10"], "--grpc-port"),
    (["--web-port", "9100"], "--web"),  # a web port without the web viewer
    (["--screenshot", "shot.png", "--web"], "--screenshot"),
])
def test_replay_bad_address_or_port_is_one_line(tmp_path, capsys, extra, named):
    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "20", "--record")
    assert main(["replay", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err


def test_replay_port_in_use_is_one_line(tmp_path, capsys):
    import socket

    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "20", "--record")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["replay", str(out), "--web", "--grpc-port", str(port)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"port {port}" in err[0] and "in use" in err[0], err


def test_replay_web_listens_on_loopback_only_and_goes_with_its_process(tmp_path):
    """A real web viewer: its listening sockets are on 127.0.0.1 only (rerun alone would take 0.0.0.0),
    and SIGTERM to npgpe takes the viewer and its ports down with it."""
    import psutil

    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "20", "--record")
    web_port, grpc_port = _free_ports(2)
    npgpe = subprocess.Popen([*CLI, "replay", str(out), "--web", "--web-port", str(web_port),
                              "--grpc-port", str(grpc_port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    viewer = None
    try:
        deadline = time.monotonic() + 60
        listening: set = set()
        while {web_port, grpc_port} - {port for _, port in listening}:
            assert npgpe.poll() is None and time.monotonic() < deadline, npgpe.stderr.read() if npgpe.poll() else ""
            time.sleep(0.1)
            children = psutil.Process(npgpe.pid).children(recursive=True)
            if children:
                viewer = children[0]
                listening = {(c.laddr.ip, c.laddr.port) for c in viewer.net_connections(kind="inet")
                             if c.status == psutil.CONN_LISTEN}
        assert {ip for ip, _ in listening} == {"127.0.0.1"}, listening
        npgpe.send_signal(signal.SIGTERM)
        assert npgpe.wait(timeout=30) == 128 + signal.SIGTERM
        assert not psutil.pid_exists(viewer.pid)
        for port in (web_port, grpc_port):  # free again
            import socket

            with socket.socket() as probe:
                probe.bind(("127.0.0.1", port))
        lines = npgpe.stderr.read().splitlines()
        assert f"replay: web viewer at http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy" in lines
        assert not [line for line in lines if "anyone" in line]
    finally:
        if npgpe.poll() is None:
            npgpe.kill()
            npgpe.wait()
        if viewer is not None and viewer.is_running():
            viewer.kill()


def test_replay_bind_elsewhere_says_so(tmp_path, capsys, monkeypatch):
    """--bind 0.0.0.0 reaches the viewer's command line with a line saying who can now read the run
    (a stand-in viewer records its arguments, so that no server opens on every interface here)."""
    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "20", "--record")
    argv_file = tmp_path / "argv"
    stand_in = tmp_path / "viewer"
    stand_in.write_text(f'#!/bin/sh\necho "$@" > {argv_file}\n')
    stand_in.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(stand_in))
    web_port, grpc_port = _free_ports(2)
    assert main(["replay", str(out), "--web", "--bind", "0.0.0.0", "--web-port", str(web_port),
                 "--grpc-port", str(grpc_port)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == (f"replay: listening on every interface (0.0.0.0), ports {web_port} (web viewer) and "
                      f"{grpc_port} (data): anyone who can reach it can read this run")
    args = argv_file.read_text().split()
    assert args[args.index("--bind") + 1] == "0.0.0.0"
    assert args[args.index("--web-viewer-port") + 1] == str(web_port)
    assert args[args.index("--port") + 1] == str(grpc_port)


def test_diverging_run_stops_with_exit_3_and_keeps_its_checkpoint(tmp_path):
    out = tmp_path / "diverged"
    done = subprocess.run([*CLI, "train", "--task", "lqr", "--learner", "npg-w", "--steps", "500", "--trials", "2",
                           "--set", "alpha=1e300", "--checkpoint-every", "1", "--workers", "1", "--quiet",
                           "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 3 and "Traceback" not in done.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["diverged"] is True
    assert all(np.isnan(v) for v in result["final_average_reward_per_trial"])
    with np.load(out / "checkpoints" / "chunk-0.npz") as checkpoint:  # the last good step, readable
        assert 0 < int(checkpoint["step"]) < 500
        assert all(np.isfinite(checkpoint[k]).all() for k in checkpoint.files if k.startswith("learner/"))


def test_recorded_average_reward_is_the_running_window_mean(tmp_path):
    from test_recording import read_rrd, scalars

    out = _train(tmp_path, "rec", "--task", "lqr", "--learner", "npgpe", "--steps", "60", "--window", "10",
                 "--record", "--workers", "1")
    series = scalars(read_rrd(out / "run.rrd")[1]["/trial/0/reward"])  # columns: reward, average_reward
    reward, average = series[:, 0], series[:, 1]
    expected = [reward[t - t % 10: t + 1].mean() for t in range(60)]
    np.testing.assert_allclose(average, expected, rtol=1e-12)
    with np.load(out / "curves.npz") as curves:
        np.testing.assert_allclose(curves["window_reward"][0], reward.reshape(6, 10).mean(axis=1), rtol=1e-12)
