"""An animation of a learned gait: a finished run's greedy policy driving its MuJoCo scene.

    python tools/gait_animation.py RUN_DIR [RUN_DIR ...] [--trial best|K] [--steps 50] [--fps F]
                                   [--stride S] [--size 320x240] [--seed 0] --out docs/figures/gait.gif

The trial shown is ``--trial K`` of the first run, or with ``--trial best`` (the default) the trial with the
highest greedy score (result.json's ``greedy_average_reward_per_trial``) over every run given, so that
several runs (say an NPG(u) and an NPG(w) run) give the best overall. Its final mean w acts through
``Run.policy`` (ψ(s, w) on the run's frozen normalised state, clipped to the action space as in training)
from ``reset(seed=--seed)`` for up to ``--steps`` agent steps, stopping where the episode ends (a fall).

The scene: a dm_control task (the crawler) through ``gym.make("npgpe/<Task>", render_mode="rgb_array")``,
whose tracking camera follows the robot over the floor; two visual-only settings differ from the MJCF
(neither enters the physics): the camera is raised and tilted down (``CAMERA_PITCH``) to show the floor
rather than the sky, and the headlight is brighter (``HEADLIGHT``), since the model's one light stays above
the origin. A suite or ``gym:`` task renders its gymnasium MuJoCo environment's own model and data with the
model's "track" camera (the headlight brightened alike).

One frame every ``--stride`` agent steps; by default the fewest steps that keep a frame at least 40 ms
(``MIN_FRAME_S``: a GIF's shorter frames are stretched by browsers), so that the default ``--fps`` =
1 / (stride × control period) plays in real time: 5 fps for the crawler (0.2 s per step), 25 fps with a
stride of 5 for Hopper (8 ms per step). Each frame says the root's distance from its start and the
simulated time. The file is a looping GIF, or an animated WebP when the name ends in ``.webp``. Prints the
run, trial, learner, seed, steps, the run's greedy score (and speed, for the crawler) and the speed over
the steps shown, for the caption.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import npgpe  # noqa: F401, I001  (before numpy: npgpe._kernels loads the same SIMD kernels on every CPU)
import gymnasium as gym
import mujoco
import numpy as np

import tasks
from npgpe.integrations import gymnasium as envs
from npgpe.cli.common import write_out_json
from npgpe.training import Run, load_run


@dataclass
class Choice:
    """One trial of one run: the controller to animate and its greedy score from the run's result."""

    run: Run
    trial: int

    @property
    def greedy_reward(self) -> float:
        return float(self.run.result["greedy_average_reward_per_trial"][self.trial])

    @property
    def greedy_speed(self) -> float | None:
        period = tasks.get(self.run.config.task).control_period
        return None if period is None else self.greedy_reward / period


def choose(runs: list[Run], trial: str | int) -> Choice:
    """``trial`` of the first run, or ("best") the trial with the highest greedy reward of every run."""
    if trial != "best":
        trials = len(runs[0].final_mean_params)
        if not 0 <= int(trial) < trials:
            raise ValueError(f"--trial {trial} outside 0..{trials - 1} of {runs[0].path}")
        return Choice(runs[0], int(trial))
    tasks_given = {run.config.task for run in runs}
    if len(tasks_given) > 1:
        raise ValueError(f"the runs are of different tasks ({', '.join(sorted(tasks_given))}); give runs of one task")
    candidates = [Choice(run, k) for run in runs for k in range(len(run.final_mean_params))]
    return max(candidates, key=lambda c: c.greedy_reward)


#: Downward tilt (rad) of the tracking camera, which the MJCF points level, 0.8 m to the robot's side.
CAMERA_PITCH = np.deg2rad(20.0)
#: The headlight's ambient and diffuse intensity (MuJoCo's defaults: 0.1 and 0.4).
HEADLIGHT = (0.35, 0.6)


def _picture_settings(model) -> None:
    """Tilt camera 0 down by CAMERA_PITCH about its x axis (raised to keep its aim) and brighten the headlight."""
    if model.ncam > 0:
        x_axis = np.array([1.0, 0.0, 0.0])
        y_axis = np.array([0.0, np.sin(CAMERA_PITCH), np.cos(CAMERA_PITCH)])
        z_axis = np.cross(x_axis, y_axis)  # the camera looks along −z
        frame = np.column_stack([x_axis, y_axis, z_axis]).reshape(-1)
        mujoco.mju_mat2Quat(model.cam_quat[0], frame)
        rise = abs(model.cam_pos[0, 1]) * np.tan(CAMERA_PITCH)
        model.cam_pos[0, 2] += rise
        # a tracking camera (mode trackcom) takes its offset and orientation from these reference values
        model.cam_pos0[0, 2] += rise
        model.cam_poscom0[0, 2] += rise
        model.cam_mat0[0] = frame
    model.vis.headlight.ambient[:] = HEADLIGHT[0]
    model.vis.headlight.diffuse[:] = HEADLIGHT[1]


@dataclass
class Rollout:
    frames: list[np.ndarray]   # (height, width, 3) uint8, frames[0] before the first step, then one every `stride` steps
    torso_x: np.ndarray        # (len(frames),) m, the root's x at each frame
    frame_steps: np.ndarray    # (len(frames),) the agent step each frame shows (0: the reset)
    rewards: np.ndarray        # (steps taken,) r_t
    period: float              # seconds per agent step
    ended: bool                # the episode terminated or was truncated before the steps asked for


def _scene(task: str, task_kwargs: dict, steps: int, width: int, height: int, seed: int):
    """(env, observation, qpos, render, period) of ``task``'s MuJoCo scene after ``reset(seed=seed)``: the
    npgpe/ env of a dm_control task (``_picture_settings`` applied), or the gymnasium environment a suite
    or ``gym:`` task is made of, drawn by its own "track" camera. ValueError for a task without a scene."""
    gym_id = tasks.gymnasium_id(task)
    if gym_id is None:
        if tasks.get(task).control_period is None:
            raise ValueError(f"task {task!r} has no MuJoCo scene to animate")
        env = gym.make(envs.env_id(task), render_mode="rgb_array", width=width, height=height,
                       max_episode_steps=steps, **task_kwargs)
        observation = _reset(env, seed)
        physics = env.unwrapped.physics
        _picture_settings(physics.model.ptr)
        mujoco.mj_camlight(physics.model.ptr, physics.data.ptr)  # the camera's pose now, not at the next step
        return env, observation, physics.data.qpos, env.render, tasks.get(task).control_period
    env = gym.make(gym_id, **task_kwargs)
    model, data = getattr(env.unwrapped, "model", None), getattr(env.unwrapped, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        env.close()
        raise ValueError(f"task {task!r} ({gym_id}) has no MuJoCo scene to animate")
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(model.ncam)]
    renderer = envs.HeadlessRenderer(model, width, height, camera="track" if "track" in names else None)
    model.vis.headlight.ambient[:], model.vis.headlight.diffuse[:] = HEADLIGHT
    env.close = lambda close=env.close: (renderer.close(), close())
    return env, _reset(env, seed), data.qpos, lambda: renderer.render(data), float(env.unwrapped.dt)


def _reset(env, seed: int):
    """``env.reset(seed=seed)``'s observation; the env closed if the reset fails."""
    try:
        return env.reset(seed=seed)[0]
    except BaseException:
        env.close()
        raise


def default_stride(period: float) -> int:
    """Agent steps per frame for real-time playback: the fewest that keep a frame at least MIN_FRAME_S long."""
    return max(1, int(np.ceil(MIN_FRAME_S / period - 1e-9)))


#: The shortest frame a GIF plays as written (browsers stretch delays under 20 ms to 100 ms): 25 fps.
MIN_FRAME_S = 0.04


def render_gait(choice: Choice, steps: int, width: int, height: int, seed: int = 0,
                stride: int | None = None) -> Rollout:
    """Up to ``steps`` agent steps of the greedy policy (``Run.policy``: ψ(s, w) on the run's frozen
    normalised state) from ``reset(seed=seed)``, one frame every ``stride`` steps (default: real time,
    ``default_stride``); it stops early where the episode ends (a fall)."""
    config = choice.run.config
    env, observation, qpos, render, period = _scene(config.task, config.task_kwargs, steps, width, height, seed)
    stride = default_stride(period) if stride is None else stride
    try:
        frames, torso_x, frame_steps, rewards, ended = [render()], [float(qpos[0])], [0], [], False
        for t in range(1, steps + 1):
            u = choice.run.policy(np.asarray(observation, dtype=float), choice.trial)  # u_t = ψ(s_t, w)
            space = env.action_space
            u = np.clip(u, space.low, space.high)  # as the task's trials step it
            observation, reward, terminated, truncated, _ = env.step(u.astype(space.dtype))
            rewards.append(reward)
            ended = (terminated or truncated) and t < steps
            if t % stride == 0 or t == steps or ended:
                frames.append(render())
                torso_x.append(float(qpos[0]))
                frame_steps.append(t)
            if ended:
                break
    finally:
        env.close()
    return Rollout(frames, np.array(torso_x), np.array(frame_steps), np.array(rewards), period, ended)


def annotate(rollout: Rollout) -> list:
    """PIL images of the frames, each with the torso's distance from its start and the simulated time."""
    from PIL import Image, ImageDraw

    images = []
    for frame, x, t in zip(rollout.frames, rollout.torso_x, rollout.frame_steps):
        image = Image.fromarray(frame)
        text = f"x = {x - rollout.torso_x[0]:+.2f} m   t = {t * rollout.period:4.1f} s"
        ImageDraw.Draw(image).text((6, 4), text, fill=(255, 255, 255))
        images.append(image)
    return images


def write_animation(images: list, path: Path, fps: float) -> None:
    """A looping animation: GIF (a palette per frame) or, for ``.webp``, an animated WebP."""
    path.parent.mkdir(parents=True, exist_ok=True)
    duration_ms = round(1000.0 / fps)
    tmp = path.with_name(path.name + ".tmp")
    if path.suffix.lower() == ".webp":
        images[0].save(tmp, format="WEBP", save_all=True, append_images=images[1:], duration=duration_ms, loop=0,
                       quality=70, method=4)
    else:
        palette = [image.convert("P", palette=1, colors=64) for image in images]  # 1: Image.Palette.ADAPTIVE
        palette[0].save(tmp, format="GIF", save_all=True, append_images=palette[1:], duration=duration_ms, loop=0,
                        optimize=True)
    tmp.replace(path)  # a failed write leaves any earlier file whole


def _size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not sep or not width.isdigit() or not height.isdigit() or int(width) < 1 or int(height) < 1:
        raise argparse.ArgumentTypeError(f"--size takes WIDTHxHEIGHT in pixels, e.g. 320x240, got {text!r}")
    return int(width), int(height)


def _trial(text: str) -> str | int:
    if text == "best":
        return text
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"--trial takes 'best' or a trial index, got {text!r}")
    return int(text)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        self.exit(2, f"error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--trial", type=_trial, default="best", help="'best' (over every run) or a trial index")
    parser.add_argument("--steps", type=int, default=50, help="agent steps shown (one frame each)")
    parser.add_argument("--fps", type=float, default=None, help="frames per second (default: real time)")
    parser.add_argument("--stride", type=int, default=None,
                        help="agent steps per frame (default: the fewest that keep frames >= 40 ms)")
    parser.add_argument("--size", type=_size, default=(320, 240), metavar="WxH")
    parser.add_argument("--seed", type=int, default=0, help="reset(seed=...) of the environment")
    parser.add_argument("--out", type=Path, required=True, help=".gif, or .webp for an animated WebP")
    parser.add_argument("--out-json", type=Path, default=None,
                        help="also write the caption's numbers (run, trial, greedy score and speed, speed shown)")
    args = parser.parse_args(argv)
    try:
        if args.steps < 1:
            raise ValueError(f"--steps must be positive, got {args.steps}")
        if args.fps is not None and not args.fps > 0:
            raise ValueError(f"--fps must be positive, got {args.fps}")
        if args.out.suffix.lower() not in (".gif", ".webp"):
            raise ValueError(f"--out must end in .gif or .webp, got {args.out.name}")
        if args.stride is not None and args.stride < 1:
            raise ValueError(f"--stride must be positive, got {args.stride}")
        runs = [load_run(path) for path in args.runs]
        choice = choose(runs, args.trial)
        spec = tasks.get(choice.run.config.task)
        rollout = render_gait(choice, args.steps, *args.size, seed=args.seed, stride=args.stride)
        stride = args.stride or default_stride(rollout.period)
        fps = args.fps if args.fps is not None else 1.0 / (stride * rollout.period)
        write_animation(annotate(rollout), args.out, fps)
    except (ValueError, RuntimeError) as error:
        print(f"error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"error: cannot write {args.out}: {error.strerror or error}", file=sys.stderr)
        return 2
    taken = len(rollout.rewards)
    shown_speed = (rollout.torso_x[-1] - rollout.torso_x[0]) / (taken * rollout.period)
    config = choice.run.config
    greedy = f"greedy {choice.greedy_reward:.4f} {spec.reward_unit}"
    if choice.greedy_speed is not None:
        greedy += f" = {choice.greedy_speed:.3f} m/s"
    ended = f" (the episode ended after {taken})" if rollout.ended else ""
    print(f"{args.out}: {choice.run.path} trial {choice.trial} ({config.learner}, seed {config.seed}, {config.steps} "
          f"steps x {config.trials} trials): {greedy}; shown {taken} steps{ended} in {len(rollout.frames)} frames "
          f"at {fps:g} fps, {shown_speed:.3f} m/s; {args.out.stat().st_size / 1024:.0f} KiB")
    if args.out_json is not None:
        return write_out_json(args.out_json, {
            "animation": str(args.out), "run": config.to_json(), "trial": choice.trial,
            "greedy_reward": float(choice.greedy_reward), "reward_unit": spec.reward_unit,
            "greedy_speed_m_per_s": choice.greedy_speed, "steps_shown": taken, "episode_ended": bool(rollout.ended),
            "shown_speed_m_per_s": float(shown_speed), "seed": args.seed, "fps": fps,
            "runs_given": [{"run": r.config.to_json(),
                            "greedy_reward_per_trial": [float(g) for g in r.result["greedy_average_reward_per_trial"]]}
                           for r in runs]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
