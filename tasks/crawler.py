"""Crawler domain: Kimura's two-link arm crawling robot, task ``forward``.

The agent sets the arm's servo targets once per control period (0.2 s by
default, the ``control_period`` option); the reward is how far the torso moved
forward (+x, metres) during that step. The task is continuing: no termination,
discount 1. The observation is the measured arm joint angles (``observation =
"joints"``) or, as on Kimura's real crawling robots, which fed the previously
commanded servo angle back in place of a measured one, the last servo command
(``observation = "command"``); both normalised over the joint ranges to [0, 1].

The observation, the action mapping and the reward are pure module-level
functions of the physics state (:func:`joint_observation`,
:func:`action_to_ctrl`, :func:`torso_x`, :func:`forward_reward`,
:func:`reset_data`), batched over leading axes. The :class:`Forward` task uses
them, and so can code that steps many ``mujoco.MjData`` itself::

    model = load_model()
    datas = [mujoco.MjData(model) for _ in range(k)]
    for d in datas:
        reset_data(model, d)
    ctrl = action_to_ctrl(model, u)                 # u: (k, n_arm)
    x0 = torso_x(np.stack([d.qpos for d in datas]))
    for d, c in zip(datas, ctrl):
        d.ctrl[:] = c
        mujoco.mj_step(model, d, n_substeps(model))
    qpos = np.stack([d.qpos for d in datas])
    reward = forward_reward(x0, torso_x(qpos))
    obs = joint_observation(model, qpos)

This reproduces ``env.step`` bit for bit (see tests/test_crawler_task.py).
"""

from __future__ import annotations

import collections
import math
import numbers
import os
from pathlib import Path

import mujoco as mj
import numpy as np
from dm_control import mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from crawler_mjcf import MODEL_PATH

#: Seconds one agent step holds the servo targets (see crawler_mjcf/README.md); the default of the
#: ``control_period`` option.
CONTROL_PERIOD = 0.2
#: What the agent observes: the measured joint angles, or the last servo command (Kimura's robots).
OBSERVATIONS = ("joints", "command")
#: Physics timestep of the default model (s).
TIMESTEP = 0.01
#: Physics steps per agent step for the default model: CONTROL_PERIOD / TIMESTEP.
N_SUBSTEPS = 20
#: Seconds the robot settles on the floor, servos at the home targets, before an episode.
SETTLE_TIME = 1.0
#: Name of the keyframe the episode starts from before settling.
HOME_KEY = "home"
#: Name of the arm's tip geom.
TIP_GEOM = "tip"
#: Name of the root slide-x joint; it must be the model's first joint (qpos[0]).
ROOT_X_JOINT = "root_x"
#: Name of the root pitch hinge (qpos[2]); positive = nose down.
ROOT_PITCH_JOINT = "root_pitch"

_ROOT_PITCH_QPOS = 2


# --------------------------------------------------------------------------- model


def _check_structure(model: mj.MjModel) -> None:
    """Raises ValueError (message without the file name) if ``model`` is not a crawler."""
    if model.njnt < 1 or model.joint(0).name != ROOT_X_JOINT or model.jnt_type[0] != mj.mjtJoint.mjJNT_SLIDE \
            or model.jnt_qposadr[0] != 0 or not np.allclose(model.jnt_axis[0], (1.0, 0.0, 0.0)):
        raise ValueError(f"its first joint must be the slide-x joint {ROOT_X_JOINT!r} at qpos[0]")
    pitch = mj.mj_name2id(model, mj.mjtObj.mjOBJ_JOINT, ROOT_PITCH_JOINT)
    if pitch < 0 or model.jnt_qposadr[pitch] != _ROOT_PITCH_QPOS or model.jnt_type[pitch] != mj.mjtJoint.mjJNT_HINGE:
        raise ValueError(f"it needs the pitch hinge {ROOT_PITCH_JOINT!r} at qpos[{_ROOT_PITCH_QPOS}]")
    if model.nu < 2:
        raise ValueError(f"it needs at least 2 arm servos, has {model.nu} actuators")
    for i in range(model.nu):
        name = model.actuator(i).name or f"#{i}"
        if model.actuator_trntype[i] != mj.mjtTrn.mjTRN_JOINT:
            raise ValueError(f"actuator {name!r} does not drive a joint")
        j = model.actuator_trnid[i, 0]
        if model.jnt_type[j] != mj.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"actuator {name!r} drives a joint that is not a hinge")
        lo, hi = model.actuator_ctrlrange[i]
        if not model.actuator_ctrllimited[i] or not lo < hi:
            raise ValueError(f"actuator {name!r} needs a ctrlrange with low < high")
        lo, hi = model.jnt_range[j]
        if not lo < hi:
            raise ValueError(f"joint {model.joint(j).name!r} needs a range with low < high")
    if len(set(model.actuator_trnid[:, 0].tolist())) != model.nu:
        raise ValueError("two actuators drive the same joint")
    if mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, TIP_GEOM) < 0:
        raise ValueError(f"it has no geom named {TIP_GEOM!r}")


def load_model(model: str | os.PathLike | mj.MjModel | None = None,
               control_period: float = CONTROL_PERIOD) -> mj.MjModel:
    """The compiled crawler model: the default file for None, else the MJCF file at ``model``
    (a compiled MjModel is checked and returned as it is).

    Raises ValueError with a one-line message naming the file if it is missing,
    malformed, or not a crawler model (root joints, arm servos, tip geom, a
    timestep that divides ``control_period``).
    """
    if isinstance(model, mj.MjModel):
        _check_structure(model)
        n_substeps(model, control_period)
        return model
    if model is None:
        path = MODEL_PATH
    elif isinstance(model, (str, os.PathLike)):
        path = Path(model)
    else:
        raise ValueError(f"model must be None or a path to an MJCF file, got {type(model).__name__}")
    if not path.exists():
        raise ValueError(f"crawler model file '{path}' does not exist")
    if not path.is_file():
        raise ValueError(f"crawler model file '{path}' is not a file")
    try:
        compiled = mj.MjModel.from_xml_path(str(path))
    except Exception as error:  # mujoco raises ValueError with a multi-line message
        message = " ".join(str(error).split()) or type(error).__name__
        raise ValueError(f"crawler model file '{path}' is malformed: {message}") from None
    try:
        _check_structure(compiled)
    except ValueError as error:
        raise ValueError(f"crawler model file '{path}' is not a crawler model: {error}") from None
    try:
        n_substeps(compiled, control_period)
    except ValueError as error:
        raise ValueError(f"crawler model file '{path}': {error}") from None
    return compiled


def compile_xml(xml: str, what: str) -> mj.MjModel:
    """A crawler model compiled from MJCF text (``what`` names it in errors)."""
    try:
        compiled = mj.MjModel.from_xml_string(xml)
    except Exception as error:
        raise ValueError(f"crawler model {what} is malformed: {' '.join(str(error).split())}") from None
    try:
        _check_structure(compiled)
        n_substeps(compiled)
    except ValueError as error:
        raise ValueError(f"crawler model {what} is not a crawler model: {error}") from None
    return compiled


def n_substeps(model: mj.MjModel, control_period: float = CONTROL_PERIOD) -> int:
    """Physics steps per agent step: control_period / model timestep (must divide exactly)."""
    ratio = float(control_period) / float(model.opt.timestep)
    n = int(round(ratio))
    if n < 1 or abs(n - ratio) > 1e-9 * ratio:
        raise ValueError(f"the timestep {model.opt.timestep} s does not divide the control period {control_period} s")
    return n


def arm_joint_ids(model: mj.MjModel) -> np.ndarray:
    """Ids of the arm joints, in actuator order (shoulder first)."""
    return np.asarray(model.actuator_trnid[:, 0], dtype=np.int64)


def arm_qpos_addresses(model: mj.MjModel) -> np.ndarray:
    """qpos addresses of the arm joints, in actuator order."""
    return np.asarray(model.jnt_qposadr[arm_joint_ids(model)], dtype=np.int64)


def n_arm(model: mj.MjModel) -> int:
    """Number of arm joints = number of servos = action size."""
    return int(model.nu)


# ------------------------------------------------------------------ pure functions


def joint_observation(model: mj.MjModel, qpos) -> np.ndarray:
    """Arm joint angles normalised over their joint ranges, clipped to [0, 1].

    qpos: (..., nq) -> (..., n_arm) float64.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim < 1 or qpos.shape[-1] != model.nq:
        raise ValueError(f"qpos must have shape (..., {model.nq}), got {qpos.shape}")
    return _normalised_over_joint_ranges(model, qpos[..., arm_qpos_addresses(model)])


def _normalised_over_joint_ranges(model: mj.MjModel, angles: np.ndarray) -> np.ndarray:
    """(angle − low) / (high − low) over each arm joint's range, clipped to [0, 1]."""
    ids = arm_joint_ids(model)
    lo, hi = model.jnt_range[ids, 0], model.jnt_range[ids, 1]
    return np.clip((angles - lo) / (hi - lo), 0.0, 1.0)


def command_observation(model: mj.MjModel, ctrl) -> np.ndarray:
    """Servo commands normalised over their joints' ranges, clipped to [0, 1]: what Kimura's robots fed back
    in place of a measured angle (the commanded angle, as :func:`joint_observation` scales a measured one).

    ctrl: (..., nu) -> (..., n_arm) float64.
    """
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if ctrl.ndim < 1 or ctrl.shape[-1] != model.nu:
        raise ValueError(f"ctrl must have shape (..., {model.nu}), got {ctrl.shape}")
    return _normalised_over_joint_ranges(model, ctrl)


def action_to_ctrl(model: mj.MjModel, u) -> np.ndarray:
    """Servo targets for actions ``u``: each value in [0, 1] maps linearly onto its servo's ctrlrange.

    u: (..., n_arm) -> ctrl (..., nu) float64. Finite values outside [0, 1] are
    clipped; a wrong shape or a NaN/inf raises ValueError.
    """
    try:
        u = np.asarray(u, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be an array of numbers, got {u!r}") from None
    if u.ndim < 1 or u.shape[-1] != model.nu:
        raise ValueError(f"action must have shape (..., {model.nu}), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError("action contains non-finite values (NaN or inf)")
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return lo + np.clip(u, 0.0, 1.0) * (hi - lo)


def torso_x(qpos) -> np.ndarray | float:
    """Torso x (m, from its start frame): qpos[..., 0], (..., nq) -> (...).

    Returns a copy, never a view: a value taken before stepping stays put.
    """
    x = np.array(np.asarray(qpos, dtype=np.float64)[..., 0])
    return x[()] if x.ndim == 0 else x


def torso_pitch(qpos) -> np.ndarray | float:
    """Torso pitch (rad, positive = nose down): qpos[..., 2], (..., nq) -> (...); a copy."""
    p = np.array(np.asarray(qpos, dtype=np.float64)[..., _ROOT_PITCH_QPOS])
    return p[()] if p.ndim == 0 else p


def _all_true(mask: np.ndarray) -> bool:
    """mask.all() in the one C call of count_nonzero (a reduction's Python wrapper costs more on tiny arrays)."""
    return np.count_nonzero(mask) == mask.size


def forward_reward(x_before, x_after) -> np.ndarray | float:
    """Forward displacement x_after - x_before (m); negative when the torso moved back."""
    return np.subtract(x_after, x_before)


def home_ctrl(model: mj.MjModel) -> np.ndarray:
    """Servo targets held while settling: the home keyframe's ctrl, else mid range."""
    key = mj.mj_name2id(model, mj.mjtObj.mjOBJ_KEY, HOME_KEY)
    if key >= 0:
        return np.array(model.key_ctrl[key], dtype=np.float64)
    return model.actuator_ctrlrange.mean(axis=1)


def reset_data(model: mj.MjModel, data: mj.MjData) -> None:
    """Puts ``data`` into the task's initial state, deterministically.

    The home keyframe (or qpos0 with mid-range servo targets) settles for
    SETTLE_TIME seconds; then velocities are zeroed, time is set to 0 and
    mj_forward is run. The servo targets stay at the home targets.
    """
    key = mj.mj_name2id(model, mj.mjtObj.mjOBJ_KEY, HOME_KEY)
    if key >= 0:
        mj.mj_resetDataKeyframe(model, data, key)
    else:
        mj.mj_resetData(model, data)
    data.ctrl[:] = home_ctrl(model)
    mj.mj_step(model, data, int(round(SETTLE_TIME / model.opt.timestep)))
    data.qvel[:] = 0.0
    data.time = 0.0
    mj.mj_forward(model, data)


def noisy_observation(o: np.ndarray, sensor_noise: float, rngs) -> np.ndarray:
    """o + N(0, sensor_noise²) per entry, clipped to [0, 1]; one draw of shape (n_arm,) per trial's Generator."""
    if sensor_noise <= 0.0:
        return o
    noise = np.stack([rng.normal(0.0, sensor_noise, size=o.shape[-1]) for rng in rngs])
    return np.clip(o + noise, 0.0, 1.0)


#: Largest |pitch| (rad) of a valid state: 60°. Random actions reach 10.3° over 10⁶ steps
#: (crawler_mjcf/README.md); past 60° the chassis is tipping over, not crawling.
MAX_PITCH = math.radians(60.0)
#: Valid range of the torso's height above its start frame (root_z, m): below −0.04 m its centre is at
#: the floor; above 0.25 m (over the arm's reach) it is flying. Random actions stay within −2.9 / +15 mm.
TORSO_Z_RANGE = (-0.04, 0.25)
_ROOT_Z_QPOS = 1


def invalid_state(qpos: np.ndarray, warning_counts: np.ndarray) -> list[str | None]:
    """Per trial, why the state is physically invalid, or None: non-finite qpos, |pitch| > MAX_PITCH,
    torso height outside TORSO_Z_RANGE, or a MuJoCo warning (divergence, bad contact, ...).

    qpos: (K, nq); warning_counts: (K, mjNWARNING), each trial's ``MjData.warning.number``.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    reasons: list[str | None] = [None] * len(qpos)
    pitch = np.abs(qpos[:, _ROOT_PITCH_QPOS])
    z = qpos[:, _ROOT_Z_QPOS]
    with np.errstate(invalid="ignore"):
        bad = (~np.isfinite(qpos).all(axis=1) | (pitch > MAX_PITCH) | (z < TORSO_Z_RANGE[0])
               | (z > TORSO_Z_RANGE[1]) | (np.asarray(warning_counts) > 0).any(axis=1))
    for k in np.flatnonzero(bad):
        warned = [mj.mjtWarning(i).name for i in np.flatnonzero(warning_counts[k])]
        if warned:
            reasons[k] = f"MuJoCo warning {', '.join(warned)}"
        elif not np.isfinite(qpos[k]).all():
            reasons[k] = "non-finite state"
        elif pitch[k] > MAX_PITCH:
            reasons[k] = f"torso pitched {math.degrees(pitch[k]):.0f}° (limit {math.degrees(MAX_PITCH):.0f}°)"
        else:
            reasons[k] = f"torso height {z[k]:+.3f} m outside [{TORSO_Z_RANGE[0]:+.2f}, {TORSO_Z_RANGE[1]:+.2f}] m"
    return reasons


def agent_step(model: mj.MjModel, data: mj.MjData, u, control_period: float = CONTROL_PERIOD) -> float:
    """One agent step on a bare MjData: set the servo targets for ``u``, step, return the reward."""
    data.ctrl[:] = action_to_ctrl(model, u)
    x_before = float(data.qpos[0])
    mj.mj_step(model, data, n_substeps(model, control_period))
    return float(forward_reward(x_before, data.qpos[0]))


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
        self._observation = _check_observation(observation)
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


def _check_control_period(control_period) -> float:
    if isinstance(control_period, bool) or not isinstance(control_period, numbers.Real) \
            or not math.isfinite(control_period) or control_period <= 0:
        raise ValueError(f"control_period must be a positive number of seconds, got {control_period!r}")
    return float(control_period)


def _check_observation(observation) -> str:
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {', '.join(map(repr, OBSERVATIONS))}, got {observation!r}")
    return observation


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
    control_period = _check_control_period(control_period)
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


# ----------------------------------------------------------------- K trials in one call


class CrawlerTrials:
    """K crawlers stepped together: the :class:`Forward` task's step, bit for bit, for each trial.

    Every trial starts from the same settled state (``reset_data`` once, copied); one agent step
    holds each trial's servo targets for ``n_substeps`` physics steps (``control_period`` / timestep);
    ``observation`` is "joints" or "command", as in :class:`Forward`. ``rngs[k]`` draws trial k's
    sensor noise exactly as a ``Forward(random=rngs[k])`` task would. With a finite ``time_limit``
    (s) every trial starts over from the settled state after the step at which the dm_control
    environment would return LAST (the caller's ``reset()`` on LAST, the dm_env loop).
    """

    def __init__(self, rngs: list[np.random.Generator], model: str | os.PathLike | mj.MjModel | None = None,
                 sensor_noise: float = 0.0, time_limit: float = float("inf"),
                 control_period: float = CONTROL_PERIOD, observation: str = "joints"):
        self.control_period = _check_control_period(control_period)
        self.observation = _check_observation(observation)
        self.model = load_model(model, self.control_period)
        self.rngs = list(rngs)
        self.sensor_noise = float(sensor_noise)
        self.n_substeps = n_substeps(self.model, self.control_period)
        self.datas = [mj.MjData(self.model) for _ in self.rngs]
        self._initial = mj.MjData(self.model)
        reset_data(self.model, self._initial)  # deterministic: settle once, copy to every trial
        # the dm_control Environment's rule: LAST once the step count reaches time_limit / (timestep · n)
        self._step_limit = time_limit / (float(self.model.opt.timestep) * self.n_substeps)
        self.joint_names = [self.model.joint(int(j)).name for j in arm_joint_ids(self.model)]
        self._arm_qpos = arm_qpos_addresses(self.model)
        # joint_observation, command_observation and action_to_ctrl with their constants computed once
        # (the same arithmetic)
        ids = arm_joint_ids(self.model)
        self._joint_low, self._joint_span = self.model.jnt_range[ids, 0], self.model.jnt_range[ids, 1] - self.model.jnt_range[ids, 0]
        ctrlrange = self.model.actuator_ctrlrange
        self._ctrl_low, self._ctrl_span = ctrlrange[:, 0].copy(), ctrlrange[:, 1] - ctrlrange[:, 0]
        self._poses = [(d.xpos, d.xquat) for d in self.datas]  # live views into each MjData
        self._stepped = [(d, d.ctrl, d.qpos) for d in self.datas]
        # the box of valid qpos for check_valid: pitch and height as invalid_state, the rest finite (|q| < 1e9)
        self._valid_low, self._valid_high = np.full(self.model.nq, -1e9), np.full(self.model.nq, 1e9)
        self._valid_low[_ROOT_PITCH_QPOS], self._valid_high[_ROOT_PITCH_QPOS] = -MAX_PITCH, MAX_PITCH
        self._valid_low[_ROOT_Z_QPOS], self._valid_high[_ROOT_Z_QPOS] = TORSO_Z_RANGE
        self._warnings = [d.warning.number for d in self.datas]
        self.reset()

    def reset(self) -> None:
        """Every trial back to the settled initial state; draws a fresh observation."""
        for data in self.datas:
            mj.mj_copyData(data, self.model, self._initial)
        self.qpos = np.stack([d.qpos for d in self.datas])
        self.commands = np.tile(self._initial.ctrl, (len(self.datas), 1))
        self.episode_steps = 0
        self._observation = self._observe()

    def _observe(self) -> np.ndarray:
        observed = self.commands if self.observation == "command" else self.qpos[:, self._arm_qpos]
        o = ((observed - self._joint_low) / self._joint_span).clip(0.0, 1.0)  # the method is np.clip, called directly
        return noisy_observation(o, self.sensor_noise, self.rngs) if self.sensor_noise > 0.0 else o

    def observe(self) -> np.ndarray:
        """o_t (K, n_arm): the joint angles, or the last servo commands, normalised to [0, 1] (with sensor
        noise, if any)."""
        return self._observation

    def step(self, u: np.ndarray) -> np.ndarray:
        """Holds servo targets for actions u (K, n_arm) one control period; r_t (K,) = forward displacement."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (len(self.datas), self.model.nu) or not _all_true(np.isfinite(u)):
            action_to_ctrl(self.model, u[None] if u.ndim == 1 else u)  # raises the one-line error
            raise ValueError(f"actions must have shape ({len(self.datas)}, {self.model.nu}), got {u.shape}")
        ctrl = self._ctrl_low + u.clip(0.0, 1.0) * self._ctrl_span  # = action_to_ctrl(model, u)
        x_before = self.qpos[:, 0].copy()
        model, n_substeps, qpos = self.model, self.n_substeps, self.qpos
        for k, (data, data_ctrl, data_qpos) in enumerate(self._stepped):
            data_ctrl[:] = ctrl[k]
            mj.mj_step(model, data, nstep=n_substeps)
            qpos[k] = data_qpos
        self.commands = ctrl
        reward = forward_reward(x_before, qpos[:, 0])
        self._observation = self._observe()
        self.episode_steps += 1
        if self.episode_steps >= self._step_limit:  # the environment's LAST observation is drawn, then reset
            self.reset()
        return reward

    def check_valid(self) -> tuple[int, str] | None:
        """(trial, reason) of the first trial in a physically invalid state (:func:`invalid_state`), or None."""
        q = self.qpos
        # the common case in three vector operations: every qpos entry inside its box (NaN fails a comparison)
        if _all_true((q >= self._valid_low) & (q <= self._valid_high)) and not any(map(np.count_nonzero, self._warnings)):
            return None
        for k, reason in enumerate(invalid_state(self.qpos, np.stack(self._warnings))):
            if reason is not None:
                return k, reason
        return None

    @property
    def sim_time(self) -> float:
        return float(self.datas[0].time)

    def joint_angles(self) -> np.ndarray:
        return self.qpos[:, self._arm_qpos]

    def body_poses(self, trials: list[int]) -> tuple[np.ndarray, np.ndarray]:
        return (np.stack([self._poses[k][0] for k in trials]),
                np.stack([self._poses[k][1] for k in trials]))

    def get_state(self) -> dict[str, np.ndarray]:
        spec = mj.mjtState.mjSTATE_INTEGRATION
        states = np.empty((len(self.datas), mj.mj_stateSize(self.model, spec)))
        for k, data in enumerate(self.datas):
            mj.mj_getState(self.model, data, states[k], spec)
        return {"physics": states, "commands": self.commands, "observation": self._observation,
                "episode_steps": np.array(self.episode_steps)}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        spec = mj.mjtState.mjSTATE_INTEGRATION
        expected = (len(self.datas), mj.mj_stateSize(self.model, spec))
        if np.shape(state["physics"]) != expected:
            raise ValueError(f"physics state must have shape {expected}, got {np.shape(state['physics'])}")
        for k, data in enumerate(self.datas):
            mj.mj_setState(self.model, data, state["physics"][k], spec)
            mj.mj_forward(self.model, data)
            self.qpos[k] = data.qpos
        self.commands = np.array(state["commands"], dtype=float)
        self._observation = np.array(state["observation"], dtype=float)
        self.episode_steps = int(state["episode_steps"])


# ----------------------------------------------------------------- registration

def _option_check(check):
    def checked(value):
        try:
            return check(value)
        except ValueError as error:
            raise ValueError(f"task option {error}") from None
    return checked


def _spec(environment, trials, n_arm: int, learner_defaults, reference, description, gym_id) -> "tasks.TaskSpec":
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
            "control_period": tasks.Option(CONTROL_PERIOD, _option_check(_check_control_period),
                                           "seconds per agent step, a multiple of the model's timestep"),
            "observation": tasks.Option("joints", _option_check(_check_observation),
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
    "vpg-w": {"alpha": 1e-3, "init_std": 1.0},
    "npg-u": {"alpha": 0.1, "init_std": 0.2},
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

SPEC = tasks.register("crawler", _spec(
    forward, CrawlerTrials, 2, LEARNER_DEFAULTS, {"empirical_optimum": EMPIRICAL_OPTIMUM},
    "Kimura's two-link arm crawler: reward = forward displacement per 0.2 s step", "Crawler-v0"))
