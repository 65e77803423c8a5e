"""Crawler domain: Kimura's two-link arm crawling robot, task ``forward``, registered as "crawler".

The agent sets the arm's servo targets once per control period (0.2 s by
default, the ``control_period`` option); the reward is how far the torso moved
forward (+x, metres) during that step. The task is continuing: no termination,
discount 1. The observation is the measured arm joint angles (``observation =
"joints"``) or, as on Kimura's real crawling robots, which fed the previously
commanded servo angle back in place of a measured one, the last servo command
(``observation = "command"``); both normalised over the joint ranges to [0, 1].

This module is the dm_control task (:class:`Physics`, :class:`Forward`, the
:func:`forward` factory), the crawler's hyper-parameters (``LEARNER_DEFAULTS``),
its reference reward (``EMPIRICAL_OPTIMUM``) and the registration. The model and
the pure functions of its state (observation, action mapping, reward, reset) are
in :mod:`tasks.crawler_model`; the K batched trials in :mod:`tasks.crawler_trials`.
Both are re-exported here, so ``tasks.crawler.load_model`` and the rest import as
before.
"""

from __future__ import annotations

import collections
import math
import numbers
import os

import mujoco as mj
import numpy as np
from dm_control import mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from crawler_mjcf import MODEL_PATH  # noqa: F401  (re-exported)
from tasks.crawler_model import (  # noqa: F401  (re-exported: tasks.crawler names them all)
    CONTROL_PERIOD, HOME_KEY, MAX_PITCH, N_SUBSTEPS, OBSERVATIONS, ROOT_PITCH_JOINT, ROOT_X_JOINT, SETTLE_TIME,
    TIMESTEP, TIP_GEOM, TORSO_Z_RANGE, check_control_period, check_observation, action_to_ctrl, agent_step,
    arm_joint_ids, arm_qpos_addresses, command_observation, compile_xml, forward_reward, home_ctrl,
    invalid_state, joint_observation, load_model, n_arm, n_substeps, noisy_observation, reset_data, torso_pitch,
    torso_x)
from tasks.crawler_trials import CrawlerTrials  # re-exported; registered below

# The domain's public surface: the dm_control task, the batched trials, the model and its pure functions
# (what the physics benchmarks and the tests of the model use), the constants and the registration.
__all__ = [
    "Physics", "Forward", "forward", "CrawlerTrials", "task_spec", "SPEC", "LEARNER_DEFAULTS", "EMPIRICAL_OPTIMUM",
    "MODEL_PATH", "CONTROL_PERIOD", "TIMESTEP", "N_SUBSTEPS", "load_model", "compile_xml", "action_to_ctrl",
    "agent_step", "reset_data", "home_ctrl", "forward_reward", "invalid_state", "joint_observation",
    "command_observation", "noisy_observation", "torso_x", "torso_pitch", "arm_joint_ids", "arm_qpos_addresses",
    "n_arm", "n_substeps", "check_control_period", "check_observation",
]


# ----------------------------------------------------------------- dm_control parts


class Physics(mujoco.Physics):
    """Physics with named accessors for the crawler."""

    def torso_x(self) -> float:
        """Torso x (m)."""
        return float(torso_x(self.data.qpos))

    def torso_pitch(self) -> float:
        """Torso pitch (rad, positive = nose down)."""
        return float(torso_pitch(self.data.qpos))

    def joint_angles(self) -> np.ndarray:
        """Arm joint angles (rad), shoulder first."""
        return np.array(self.data.qpos[arm_qpos_addresses(self.model.ptr)])

    def tip_contact(self) -> bool:
        """Whether the arm tip touches the floor."""
        tip = mj.mj_name2id(self.model.ptr, mj.mjtObj.mjOBJ_GEOM, TIP_GEOM)
        ncon = self.data.ncon
        if ncon == 0:
            return False
        geoms = np.asarray(self.data.ptr.contact.geom[:ncon])
        return bool(np.any(geoms == tip))


class Forward(base.Task):
    """Crawl forward: reward = forward displacement of the torso per agent step."""

    def __init__(self, sensor_noise: float = 0.0, random=None, observation: str = "joints"):
        """sensor_noise: standard deviation of Gaussian noise added to the observation (0 = off).

        random: a numpy Generator (drawn from exactly as :class:`CrawlerTrials` draws for its trial),
        an int seed, or None.
        observation: "joints" (measured joint angles) or "command" (the last servo command), see OBSERVATIONS.
        """
        self._sensor_noise = float(sensor_noise)
        self._observation = check_observation(observation)
        self._x_before = 0.0
        self._noise_rng = random if isinstance(random, np.random.Generator) else np.random.default_rng(random)
        super().__init__(random=None if isinstance(random, np.random.Generator) else random)

    @property
    def sensor_noise(self) -> float:
        return self._sensor_noise

    def initialize_episode(self, physics):
        reset_data(physics.model.ptr, physics.data.ptr)
        self._x_before = physics.torso_x()
        super().initialize_episode(physics)

    def action_spec(self, physics):
        return specs.BoundedArray(shape=(physics.model.nu,), dtype=np.float64, minimum=0.0, maximum=1.0,
                                  name="servo_targets")

    def observation_spec(self, physics):
        n = physics.model.nu
        return collections.OrderedDict({self._observation: specs.BoundedArray(
            shape=(n,), dtype=np.float64, minimum=0.0, maximum=1.0, name=self._observation)})

    def before_step(self, action, physics):
        action = getattr(action, "continuous_actions", action)
        ctrl = action_to_ctrl(physics.model.ptr, action)
        if ctrl.ndim != 1:
            raise ValueError(f"action must have shape ({physics.model.nu},), got {np.shape(action)}")
        np.copyto(physics.data.ctrl, ctrl)
        self._x_before = physics.torso_x()

    def get_observation(self, physics):
        if self._observation == "command":  # data.ctrl: the home targets after reset, then the last command
            o = command_observation(physics.model.ptr, physics.data.ctrl)
        else:
            o = joint_observation(physics.model.ptr, physics.data.qpos)
        o = noisy_observation(o[None], self._sensor_noise, [self._noise_rng])[0]
        return collections.OrderedDict({self._observation: o})

    def invalid_state(self, physics) -> str | None:
        """Why the physics state is invalid (see :func:`invalid_state`), or None."""
        return invalid_state(physics.data.qpos[None], physics.data.ptr.warning.number[None])[0]

    def get_reward(self, physics):
        return float(forward_reward(self._x_before, physics.torso_x()))


def forward(time_limit: float = float("inf"), random=None, model: str | os.PathLike | mj.MjModel | None = None,
            sensor_noise: float = 0.0, control_period: float = CONTROL_PERIOD, observation: str = "joints",
            environment_kwargs: dict | None = None) -> control.Environment:
    """The crawler ``forward`` task as a dm_control Environment.

    Args:
      time_limit: episode length in seconds (default: unlimited, continuing task).
      random: seed or numpy RandomState for the task's randomness (sensor noise).
      model: None for the default model, or a path to a crawler MJCF file.
      sensor_noise: standard deviation of Gaussian observation noise (>= 0).
      control_period: seconds one agent step holds the servo targets; a multiple of the model's timestep.
      observation: "joints" (measured joint angles) or "command" (the last servo command).
      environment_kwargs: extra keyword arguments for control.Environment
        (not n_sub_steps / control_timestep: ``control_period`` sets them).
    """
    if isinstance(time_limit, bool) or not isinstance(time_limit, numbers.Real) or math.isnan(time_limit) \
            or time_limit <= 0:
        raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    if isinstance(sensor_noise, bool) or not isinstance(sensor_noise, numbers.Real) \
            or not math.isfinite(sensor_noise) or sensor_noise < 0:
        raise ValueError(f"sensor_noise must be a finite number >= 0, got {sensor_noise!r}")
    control_period = check_control_period(control_period)
    environment_kwargs = dict(environment_kwargs or {})
    for fixed in ("n_sub_steps", "control_timestep"):
        if fixed in environment_kwargs:
            raise ValueError(f"environment_kwargs may not set {fixed!r}: the task option control_period sets it")
    compiled = load_model(model, control_period)
    physics = Physics.from_model(wrapper.MjModel(compiled))
    task = Forward(sensor_noise=sensor_noise, random=random, observation=observation)
    try:
        return control.Environment(physics, task, time_limit=time_limit,
                                   n_sub_steps=n_substeps(compiled, control_period), **environment_kwargs)
    except TypeError as error:
        raise ValueError(f"bad environment_kwargs: {error}") from None


# ----------------------------------------------------------------- registration

def _option_check(check):
    def checked(value):
        try:
            return check(value)
        except ValueError as error:
            raise ValueError(f"task option {error}") from None
    return checked


def task_spec(environment, trials, n_arm: int, learner_defaults, reference, description, gym_id) -> "tasks.TaskSpec":
    return tasks.TaskSpec(
        environment=environment, trials=trials,
        controller=("sigmoid-perceptron", {"n_observations": n_arm, "n_controls": n_arm}),
        learner_defaults=learner_defaults,
        options={
            "model": tasks.Option(None, tasks.optional_path("model"), "path of a crawler MJCF file (None: the default)"),
            "sensor_noise": tasks.Option(0.0, tasks.non_negative_number("sensor_noise"),
                                         "std of Gaussian noise on the observation"),
            "time_limit": tasks.Option(float("inf"), tasks.positive_or_inf("time_limit"),
                                       "seconds per episode (inf: one continuing episode)"),
            "control_period": tasks.Option(CONTROL_PERIOD, _option_check(check_control_period),
                                           "seconds per agent step, a multiple of the model's timestep"),
            "observation": tasks.Option("joints", _option_check(check_observation),
                                        "'joints' (measured angles) or 'command' (the last servo command)"),
        },
        greedy_steps=500, reference=reference, reward_unit="m per step", control_period=CONTROL_PERIOD,
        description=description, task_name="forward", gym_id=gym_id)


#: The crawler's hyper-parameters per learner: npg-w, npg-u and nac-u from the equal-budget sweep of
#: tools/tune_crawler.py (docs/results/tuning_crawler.json), then re-checked at 100 000 steps by
#: tools/horizon_study.py (docs/HORIZON.md); the others are unswept placeholders.
LEARNER_DEFAULTS = {
    # α: 0.3162, the 20 000-step choice, loses reward by 100 000 steps as C grows (max std 33 → 600);
    # 0.1 is slower at 20 000 steps but still rises at 100 000 (docs/HORIZON.md)
    "npg-w": {"alpha": 0.1, "init_std": 1.0},
    "npg-w-bounded": {"alpha": 0.1, "init_std": 1.0},  # npg-w's, with the bound
    "npg-w-diag": {"alpha": 0.1, "init_std": 1.0},
    "npg-w-lowrank": {"alpha": 0.1, "init_std": 1.0},  # npg-w's
    "vpg-w": {"alpha": 1e-3, "init_std": 1.0},
    # fisher_rate κ = 0.01 (beyond the paper): with eq. (3)'s 1/t the Fisher lags the shrinking std and a
    # burst of outsized steps throws a trial off its gait; κ tuned on seed 7 of {0, 1e-3, 1e-2, 3e-2, 0.1},
    # 12 trials × 100 000 steps (docs/FALLS.md). trust_kl δ = 10 (beyond the paper): θ within a KL of 10 of
    # its anchor of 1 000 steps before; on the held-out seeds 2027 and 4242 (100 trials × 100 000 steps each)
    # it kept both trials that a burst threw off their gait crawling (falls 5 → 3) and changed the final
    # reward by +0.0007 ± 0.0008 m/step on each, paired per trial (docs/FALLS.md)
    "npg-u": {"alpha": 0.1, "init_std": 0.2, "fisher_rate": 0.01, "trust_kl": 10.0},
    "vpg-u": {"alpha": 1e-3, "init_std": 0.2},
    # critic_ridge: at 1e-6 the compatible weights of the saturated sigmoid's vanishing features are
    # unregularised and ‖w‖ runs away (≈ 7000 by 100 000 steps) as the reward declines (docs/HORIZON.md)
    "nac-u": {"alpha": 15.81, "init_std": 0.1, "state_basis": "linear", "critic_ridge": 0.1},
    # the episodic methods: the initial exploration spread of the scale pilot (tools/leaderboard_pilot.py,
    # docs/results/leaderboard_pilot.json: of σ ∈ {0.5, 1.58, 5, 15.8}, 4 trials × 20 000 steps, seed 1000);
    # the generic defaults sit on the crawler's plateau around w = 0 (docs/LEADERBOARD.md)
    "ars": {"noise": 15.81, "step_size": 3.162},
    "pgpe": {"init_std": 15.81},
    "cma-es": {"init_std": 5.0},
    "sep-cma-es": {"init_std": 5.0},
    "snes": {"init_std": 5.0},
    "xnes": {"init_std": 15.81},
    "fd": {"perturbation_std": 0.5, "step_size": 0.0625},
}
#: Greedy reward per step of the best sigmoid-perceptron controller found by CMA-ES
#: (tools/crawler_optimum.py, docs/results/crawler_optimum.json): 0.0781 m/step = 0.39 m/s.
EMPIRICAL_OPTIMUM = 0.078113354176794

import tasks  # noqa: E402  (the registry; tasks/__init__ imports this module after defining it)

SPEC = tasks.register("crawler", task_spec(
    forward, CrawlerTrials, 2, LEARNER_DEFAULTS, {"empirical_optimum": EMPIRICAL_OPTIMUM},
    "Kimura's two-link arm crawler: reward = forward displacement per 0.2 s step", "Crawler-v0"))
