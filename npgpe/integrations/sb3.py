"""A Stable-Baselines3 callback that records an SB3 run as an NPGPE run is recorded: ``npgpe replay`` opens it.

    from npgpe.sb3 import RecordingCallback
    model = PPO("MlpPolicy", gym.make("npgpe/Crawler-v0"), seed=0)
    model.learn(20_000, callback=RecordingCallback("ppo.rrd"))

This module imports ``stable_baselines3`` (the ``[baselines]`` extra), so nothing else in ``npgpe``
imports it. The file has the layout of :mod:`npgpe.recording` (its :class:`~npgpe.recording.Recorder`
writes it): for each recorded environment r of the vector env, ``trial/<r>/joints/angle`` and
``trial/<r>/joints/command`` (the joint angles and the executed servo commands, named by joint),
``trial/<r>/reward`` (r_t and the average reward of the open learning-curve window, as an NPGPE run
logs it), ``trial/<r>/robot/<body>`` (every body's world pose) under the static ``world/`` and robot
geometry. A neural-network policy has no controller ψ(s, w), so the controller and theta entities are
absent; ``trial/<r>/exploration`` holds the policy's action standard deviations σ = exp(log σ) where the
policy has state-independent ones (PPO's, A2C's diagonal Gaussian), and is absent otherwise (SAC's σ
depends on the state).

Timelines: ``step`` counts the agent steps of each environment from 0; ``sim_time`` is step × the
task's control period, the simulated time the learner has lived through (each episode's physics clock
starts again at its reset). A step that ends an episode is logged with its reward, but the vector env
has already reset that environment, so its pose and joint angles are those of the next episode's start.
"""

from __future__ import annotations

import os

import numpy as np

from npgpe.integrations.llvm import keep_triton_out

keep_triton_out()  # before torch's first optimizer step imports triton (npgpe/integrations/llvm.py)

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import tasks  # noqa: E402
from npgpe.recording import Recorder  # noqa: E402

#: Learning-curve windows per run, as ``npgpe train``'s default window (steps / 100).
WINDOWS_PER_RUN = 100


def _dummy_vec_env(vec_env) -> DummyVecEnv:
    """The DummyVecEnv under any VecEnv wrappers (VecNormalize, VecMonitor, ...)."""
    while not isinstance(vec_env, DummyVecEnv) and hasattr(vec_env, "venv"):
        vec_env = vec_env.venv
    if not isinstance(vec_env, DummyVecEnv):
        raise ValueError(f"RecordingCallback reads the physics in this process: it needs a DummyVecEnv, "
                         f"got {type(vec_env).__name__}")
    return vec_env


class RecordingCallback(BaseCallback):
    """Writes ``path`` (.rrd) while SB3 trains: environments ``trials`` of the vector env, every ``every`` steps.

    ``window`` is the learning-curve window of the logged average reward (default: the run's
    ``total_timesteps`` / 100 steps, as ``npgpe train``); ``recording_id`` names the rerun recording
    (default ``sb3-<task>-<algorithm>-seed<seed>``).
    """

    def __init__(self, path: str | os.PathLike, trials: list[int] | None = None, every: int = 1,
                 window: int | None = None, recording_id: str | None = None, chunk_rows: int = 1000,
                 verbose: int = 0):
        super().__init__(verbose)
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be a positive integer, got {every!r}")
        if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 1):
            raise ValueError(f"window must be a positive integer, got {window!r}")
        self.path, self.trials, self.every, self.window = path, [0] if trials is None else list(trials), every, window
        self.recording_id, self.chunk_rows = recording_id, chunk_rows
        self.recorder: Recorder | None = None

    def _on_training_start(self) -> None:
        vec_env = _dummy_vec_env(self.training_env)
        if not self.trials or any(not 0 <= r < vec_env.num_envs for r in self.trials):
            raise ValueError(f"trials {self.trials} must be indices of the {vec_env.num_envs} environments")
        self._envs = [vec_env.envs[r].unwrapped for r in self.trials]
        task = getattr(self._envs[0], "task", None)
        if task not in tasks.names():
            raise ValueError("RecordingCallback records the project's environments (gym.make('npgpe/...')), "
                             f"got {type(self._envs[0]).__name__}")
        spec = tasks.get(task)
        options = self._envs[0].options
        batch = tasks.make_trials(task, [np.random.default_rng(0)], options)  # the names and model an NPGPE run records
        self._physics = [env.physics for env in self._envs]
        self._model = None if self._physics[0] is None else self._physics[0].model.ptr
        self._joint_names = list(batch.joint_names)
        self._period = options.get("control_period", spec.control_period) or 1.0
        action_space = self._envs[0].action_space
        self._action_low, self._action_high = action_space.low.astype(float), action_space.high.astype(float)
        total = int(self.locals.get("total_timesteps", 0)) // vec_env.num_envs
        if self.window is None:
            self.window = max(1, total // WINDOWS_PER_RUN)
        self._window_sum = np.zeros(len(self.trials))
        self._t = 0
        algorithm = type(self.model).__name__.lower()
        seed = getattr(self.model, "seed", None)
        self.recorder = Recorder(self.path, recording_id=self.recording_id or f"sb3-{task}-{algorithm}-seed{seed}",
                                 model=self._model, trials=self.trials, joint_names=self._joint_names,
                                 param_shape=None, chunk_rows=self.chunk_rows)

    def _exploration_scale(self) -> np.ndarray | None:
        """σ = exp(log σ) of a state-independent diagonal Gaussian policy, per action (None otherwise)."""
        log_std = getattr(self.model.policy, "log_std", None)
        if log_std is None or getattr(self.model.policy, "use_sde", False):
            return None
        sigma = np.exp(log_std.detach().cpu().numpy().astype(float).reshape(-1))
        return np.tile(sigma, (len(self.trials), 1))

    def _joint_angles(self, observations: np.ndarray) -> np.ndarray:
        if self._physics[0] is None:  # the LQR: its state s is both the observation and the "joint"
            return observations
        return np.stack([physics.named.data.qpos[self._joint_names] for physics in self._physics])

    def _commands(self, actions: np.ndarray) -> np.ndarray:
        """The executed commands: the servo targets (MuJoCo's ctrl), or the clipped action without a model."""
        if self._physics[0] is None:
            return np.clip(actions, self._action_low, self._action_high)
        return np.stack([np.array(physics.data.ctrl) for physics in self._physics])

    def _on_step(self) -> bool:
        t = self._t
        rows = self.trials
        rewards = np.asarray(self.locals["rewards"], dtype=float)[rows]
        if t % self.window == 0:
            self._window_sum[:] = 0.0
        self._window_sum += rewards
        if t % self.every == 0:
            # PPO and A2C clip their Gaussian samples to the action space ("clipped_actions"); SAC and TD3
            # pass "actions" to the env as they are
            actions = np.asarray(self.locals.get("clipped_actions", self.locals.get("actions")), dtype=float)
            actions = actions.reshape(self.training_env.num_envs, -1)[rows]
            observations = np.asarray(self.locals["new_obs"], dtype=float)[rows]
            if self._model is not None:
                body_pos = np.stack([np.array(physics.data.xpos) for physics in self._physics])
                body_quat = np.stack([np.array(physics.data.xquat) for physics in self._physics])
            else:
                body_pos = body_quat = None
            self.recorder.log_step(t, t * self._period, joint_angles=self._joint_angles(observations),
                                   commands=self._commands(actions),
                                   reward=rewards, average_reward=self._window_sum / (t % self.window + 1),
                                   theta=None, exploration_scale=self._exploration_scale(),
                                   body_pos=body_pos, body_quat=body_quat)
        self._t = t + 1
        return True

    def _on_training_end(self) -> None:
        if self.recorder is not None:
            self.recorder.close()

    def close(self) -> None:
        """Closes the file if training stopped before its end (an exception inside ``learn``)."""
        self._on_training_end()


__all__ = ["RecordingCallback", "WINDOWS_PER_RUN"]
