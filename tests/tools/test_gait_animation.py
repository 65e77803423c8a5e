"""tools/gait_animation.py: frames of a real rendering env, a robot that moves, a readable looping file."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image, ImageSequence

import npgpe
from npgpe.integrations import gymnasium as envs
from npgpe.training import RunConfig, controller_for, evaluate
from npgpe.training.rundir import RESULT, write_config, write_curves, write_json
from tasks import crawler

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "gait_animation.py"
# The crawler's empirical optimum (docs/results/crawler_optimum.json): a bang-bang gait of 0.39 m/s
OPTIMUM_W = json.loads((ROOT / "docs" / "results" / "crawler_optimum.json").read_text())["best_params"]
# the caption line: "OUT: RUN trial K (...): greedy R UNIT[ = V m/s]; shown N steps[ (the episode ended after N)]
# in M frames at F fps, S m/s; ..."
CAPTION = re.compile(r": (?P<run>\S+) trial (?P<trial>\d+) \(.*\): greedy (?P<greedy>\S+) [^;=]*?"
                     r"(?: = (?P<greedy_speed>\S+) m/s)?; shown (?P<steps>\d+) steps(?P<ended> \(the episode ended "
                     r"after \d+\))? in (?P<frames>\d+) frames at (?P<fps>\S+) fps, (?P<speed>\S+) m/s")


def _total_ms(animation) -> int:
    """Playing time of a GIF, whose writer merges equal successive frames, adding their durations."""
    total = 0
    for index in range(animation.n_frames):
        animation.seek(index)
        total += animation.info["duration"]
    return total


def _run_dir(path: Path, params: list[list[float]], greedy: list[float]) -> Path:
    """A finished run's directory as load_run reads it, holding the given final mean w per trial."""
    path.mkdir(parents=True)
    write_config(path, RunConfig(task="crawler", learner="npg-u", steps=1, trials=len(params)).to_json())
    write_json(path / RESULT, {"final_mean_params": params, "greedy_average_reward_per_trial": greedy})
    write_curves(path, {})
    return path


def _tool(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def _animate(*args) -> dict:
    """Run the tool; its caption's numbers."""
    done = _tool(*args)
    assert done.returncode == 0, done.stderr
    found = CAPTION.search(done.stdout)
    assert found, done.stdout
    return {k: (v if k in ("run", "ended") or v is None else float(v)) for k, v in found.groupdict().items()}


@pytest.mark.heavy
def test_best_is_the_highest_greedy_reward_over_every_run(tmp_path, headless_gl):
    a = _run_dir(tmp_path / "a", [[0.0] * 6] * 3, [0.01, 0.03, 0.02])
    b = _run_dir(tmp_path / "b", [[0.0] * 6] * 2, [0.025, 0.005])
    out = tmp_path / "x.gif"
    best = _animate(a, b, "--steps", "1", "--size", "16x12", "--out", out)
    assert (best["run"], best["trial"]) == (str(a), 1)
    assert best["greedy"] == pytest.approx(0.03, abs=5e-5)
    assert best["greedy_speed"] == pytest.approx(0.03 / crawler.CONTROL_PERIOD, abs=5e-4)
    first = _animate(b, a, "--trial", "0", "--steps", "1", "--size", "16x12", "--out", out)
    assert (first["run"], first["trial"]) == (str(b), 0)
    done = _tool(b, "--trial", "2", "--out", tmp_path / "y.gif")
    assert done.returncode == 2 and "outside 0..1" in done.stderr and not (tmp_path / "y.gif").exists()


@pytest.mark.heavy
def test_the_optimum_gait_moves_the_robot_by_the_sum_of_its_rewards(tmp_path, headless_gl):
    steps = 12
    run = _run_dir(tmp_path / "run", [OPTIMUM_W], [0.078])
    out = tmp_path / "gait.gif"
    shown = _animate(run, "--steps", steps, "--size", "96x64", "--out", out)
    with Image.open(out) as gif:
        assert gif.size == (96, 64) and _total_ms(gif) == (steps + 1) * 200  # steps + 1 frames of 0.2 s
        frames = [np.asarray(frame.convert("RGB")).astype(int) for frame in ImageSequence.Iterator(gif)]
    assert frames[0].std() > 0  # a scene, not a blank buffer
    assert np.abs(frames[-1][20:] - frames[0][20:]).mean() > 0.5  # the arm moved (below the caption text)
    moved = shown["speed"] * steps * crawler.CONTROL_PERIOD
    assert moved > 0.05  # 12 steps of a 0.078 m/step gait, less its start from rest
    # r_t is the forward displacement of step t: the speed shown is the library's greedy reward of those steps
    expected = float(evaluate("crawler", OPTIMUM_W, steps, seed=0)) / crawler.CONTROL_PERIOD
    assert shown["speed"] == pytest.approx(expected, abs=5e-4)


def test_the_env_reward_is_the_torso_displacement_the_animation_shows():
    """What the tool's x label relies on, to 1e-9: the env's rewards sum to the torso's displacement."""
    controller, w = controller_for("crawler"), np.asarray(OPTIMUM_W)
    env = gym.make(envs.env_id("crawler"), max_episode_steps=12)
    try:
        observation, _ = env.reset(seed=0)
        qpos = env.unwrapped.physics.data.qpos
        start, total = float(qpos[0]), 0.0
        for _ in range(12):
            u = controller(controller.state_from_observation(np.asarray(observation, dtype=float))[None], w[None])[0]
            observation, reward, _, _, _ = env.step(u.astype(np.float32))
            total += reward
        moved = float(qpos[0]) - start
    finally:
        env.close()
    assert moved > 0.05 and total == pytest.approx(moved, abs=1e-9)


@pytest.mark.heavy
def test_standing_still_moves_nothing(tmp_path, headless_gl):
    run = _run_dir(tmp_path / "run", [[0.0] * 6], [0.0])
    shown = _animate(run, "--steps", "5", "--size", "32x24", "--out", tmp_path / "still.gif")
    # u = ψ(s, 0) = ½: both servos held mid-range
    assert abs(shown["speed"] * 5 * crawler.CONTROL_PERIOD) < 0.01


@pytest.mark.heavy
def test_the_tool_animates_a_trained_run_into_a_readable_looping_gif(tmp_path, headless_gl):
    run_dir = tmp_path / "run"
    npgpe.train({"task": "crawler", "agent": "npg-u", "steps": 40, "trials": 2, "workers": 1, "greedy_steps": 20},
                run_dir)
    out = tmp_path / "figures" / "gait.gif"
    done = subprocess.run([sys.executable, str(TOOL), str(run_dir), "--steps", "6", "--size", "64x48",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "npg-u, seed 0" in done.stdout and "shown 6 steps in 7 frames at 5 fps" in done.stdout
    with Image.open(out) as gif:
        assert gif.format == "GIF" and gif.size == (64, 48)
        assert gif.info["loop"] == 0
        assert _total_ms(gif) == 7 * 200  # real time: 7 frames of one 0.2 s control period each
    webp = tmp_path / "gait.webp"
    done = subprocess.run([sys.executable, str(TOOL), str(run_dir), "--trial", "1", "--steps", "3", "--fps", "10",
                           "--size", "32x24", "--out", str(webp)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    with Image.open(webp) as animation:
        assert animation.format == "WEBP" and animation.info["loop"] == 0 and animation.size == (32, 24)
        animation.seek(animation.n_frames - 1)
        assert np.asarray(animation.convert("RGB")).std() > 0


@pytest.mark.parametrize("args, message", [
    (["missing-run", "--out", "x.gif"], "run directory missing-run does not exist"),
    (["missing-run", "--out", "x.png"], "--out must end in .gif or .webp"),
    (["missing-run", "--steps", "0", "--out", "x.gif"], "--steps must be positive"),
    (["missing-run", "--size", "320by240", "--out", "x.gif"], "--size takes WIDTHxHEIGHT"),
    (["missing-run", "--stride", "0", "--out", "x.gif"], "--stride must be positive"),
])
def test_bad_input_is_one_line_and_status_2(tmp_path, args, message):
    done = subprocess.run([sys.executable, str(TOOL), *args], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.gif").exists()


def _suite_run_dir(path: Path, task: str, W: np.ndarray, mean: np.ndarray, std: np.ndarray) -> Path:
    """A finished run of a suite task with one trial: final mean w = W row by row, a frozen normaliser."""
    path.mkdir(parents=True)
    write_config(path, RunConfig(task=task, learner="ars", steps=1, trials=1).to_json())
    write_json(path / RESULT, {"final_mean_params": [W.reshape(-1).tolist()], "greedy_average_reward_per_trial": [1.0]})
    write_curves(path, {"state_mean": mean[None], "state_std": std[None]})
    return path


def _by_hand(env_id: str, W, mean, std, steps: int, seed: int = 0) -> tuple[np.ndarray, int]:
    """The root's x after each step of gymnasium's own env under u = clip(W (s − μ) / σ), and the steps
    it took before its episode ended (or ``steps``): written here, not taken from the library."""
    env = gym.make(env_id)
    try:
        observation, _ = env.reset(seed=seed)
        xs = [float(env.unwrapped.data.qpos[0])]
        for t in range(1, steps + 1):
            u = np.clip(W @ ((observation - mean) / std), env.action_space.low, env.action_space.high)
            observation, _, terminated, truncated, _ = env.step(u.astype(env.action_space.dtype))
            xs.append(float(env.unwrapped.data.qpos[0]))
            if terminated or truncated:
                break
    finally:
        env.close()
    return np.array(xs), t


@pytest.mark.heavy
def test_a_suite_run_is_animated_from_its_gymnasium_scene_on_its_normalised_state(tmp_path, headless_gl):
    rng = np.random.default_rng(3)
    W, mean, std = rng.normal(0, 0.3, (2, 8)), rng.normal(0, 0.1, 8), rng.uniform(0.5, 2.0, 8)
    run = _suite_run_dir(tmp_path / "swimmer", "swimmer", W, mean, std)
    out = tmp_path / "swimmer.gif"
    shown = _animate(run, "--steps", 30, "--size", "64x48", "--out", out)
    xs, taken = _by_hand("Swimmer-v5", W, mean, std, 30)
    assert taken == 30 and shown["steps"] == 30 and shown["ended"] is None
    assert shown["greedy_speed"] is None  # a return per episode, not a speed
    dt = gym.make("Swimmer-v5").unwrapped.dt  # 0.04 s: one frame per step, 25 fps, real time
    assert shown["fps"] == pytest.approx(1 / dt) and shown["frames"] == 31
    assert shown["speed"] == pytest.approx((xs[-1] - xs[0]) / (30 * dt), abs=5e-4)
    with Image.open(out) as gif:
        assert gif.size == (64, 48) and _total_ms(gif) == 31 * 40
        frames = [np.asarray(frame.convert("RGB")).astype(int) for frame in ImageSequence.Iterator(gif)]
    assert frames[0].std() > 0 and np.abs(frames[-1][12:] - frames[0][12:]).mean() > 0.5


@pytest.mark.heavy
def test_a_fall_ends_the_animation_and_frames_keep_real_time(tmp_path, headless_gl):
    rng = np.random.default_rng(0)
    W, mean, std = rng.normal(0, 1.0, (3, 11)), np.zeros(11), np.ones(11)  # strong random gains: Hopper falls
    run = _suite_run_dir(tmp_path / "hopper", "hopper", W, mean, std)
    xs, taken = _by_hand("Hopper-v5", W, mean, std, 400)
    assert taken < 400  # the premise: the episode ends (unhealthy) within 400 steps
    shown = _animate(run, "--steps", 400, "--size", "48x36", "--out", tmp_path / "hopper.gif")
    assert shown["steps"] == taken and shown["ended"] == f" (the episode ended after {taken})"
    # Hopper's step is 8 ms: one frame every 5 steps plays 25 fps in real time, plus the frame of the fall
    assert shown["fps"] == pytest.approx(25) and shown["frames"] == 1 + taken // 5 + (taken % 5 > 0)
    assert shown["speed"] == pytest.approx((xs[-1] - xs[0]) / (taken * 0.008), abs=5e-4)
    every = _animate(run, "--steps", 400, "--stride", 1, "--size", "48x36", "--out", tmp_path / "every.gif")
    assert every["frames"] == taken + 1 and every["fps"] == pytest.approx(125)


def test_a_task_without_a_mujoco_scene_is_one_line_and_status_2(tmp_path):
    run = tmp_path / "lqr"
    run.mkdir()
    write_config(run, RunConfig(task="lqr", learner="npg-u", steps=1, trials=1).to_json())
    write_json(run / RESULT, {"final_mean_params": [[0.0]], "greedy_average_reward_per_trial": [0.0]})
    write_curves(run, {})
    done = _tool(run, "--out", tmp_path / "x.gif")
    assert done.returncode == 2 and "has no MuJoCo scene to animate" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.gif").exists()
