"""Hooks into the training loop, after Stable-Baselines3's ``BaseCallback`` and dm_control's observers.

A callback sees the chunk being trained (:class:`npgpe.training.loop.Chunk`: the plan, the trials,
their generators, the learner, the batched task trials, the learning curve) at five points:

    on_start(chunk, start)        before the first step (``start``: the step a resumed run continues from)
    on_step(chunk, t, s, u, r)    after step t's update and physics check: state s_t, action u_t, reward r_t
    on_window(chunk, index)       after learning-curve window ``index`` closed
    on_checkpoint(chunk, step)    before the checkpoint of the state after ``step`` steps is written
    on_end(chunk)                 after the last step, or when training stopped early (always called)

The run's recorder and progress meter are callbacks; tools add their own to measure inside a run
without copying the loop (e.g. tools/learner_internals.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class Callback:
    """The no-op base: override the hooks you need."""

    def on_start(self, chunk, start: int) -> None:
        pass

    def on_step(self, chunk, t: int, s: np.ndarray, u: np.ndarray, r: np.ndarray) -> None:
        pass

    def on_window(self, chunk, index: int) -> None:
        pass

    def on_checkpoint(self, chunk, step: int) -> None:
        pass

    def on_end(self, chunk) -> None:
        pass


class Progress(Callback):
    """Calls ``progress(steps, mean_reward)`` every ``every`` steps and once at the end."""

    def __init__(self, progress, every: int = 200):
        self.progress, self.every, self.n, self.reward_sum = progress, every, 0, 0.0

    def on_step(self, chunk, t, s, u, r) -> None:
        self.n += 1
        self.reward_sum += float(r.mean())
        if self.n == self.every:
            self.on_end(chunk)

    def on_end(self, chunk) -> None:
        if self.n:
            self.progress(self.n, self.reward_sum / self.n)
            self.n, self.reward_sum = 0, 0.0


class Recording(Callback):
    """Records the trials ``trials`` of the chunk every ``record_every`` steps to ``run.rrd`` in the run
    directory, through :class:`npgpe.recording.Recorder`. Where the directory holds recordings already (a
    resumed run, or the rerun of a chunk whose trial stopped, which trains again from step 0), it writes
    ``run-N.rrd`` and only the steps after those recorded for its trials, so that the run's files, opened
    together, hold each step of each recorded trial once; an attempt with no such step writes no file."""

    def __init__(self, run_dir: Path, trials: list[int]):
        self.run_dir, self.trials, self.recorder = Path(run_dir), list(trials), None

    def on_start(self, chunk, start: int) -> None:
        from npgpe.recording.recorder import recorded_until

        self.rows = [chunk.trials.index(k) for k in self.trials]
        existing = sorted(self.run_dir.glob("run*.rrd"))
        recorded = recorded_until(existing)
        # each recorded trial's earlier files end at the same step (they are recorded together)
        self.after = min((recorded.get(k, -1) for k in self.trials), default=-1)
        self.path = self.run_dir / ("run.rrd" if not existing else f"run-{len(existing)}.rrd")
        self.every = chunk.plan.config.record_every

    def _open(self, chunk) -> None:
        """The recorder, at the first step to record."""
        from npgpe.recording import Recorder

        config, batch, controller = chunk.plan.config, chunk.batch, chunk.plan.controller
        self.recorder = Recorder(self.path, recording_id=f"npgpe-{config.task}-{config.learner}-seed{config.seed}",
                                 model=batch.model, trials=self.trials, joint_names=batch.joint_names,
                                 param_shape=(controller.n_controls, controller.n_state),
                                 exploration_scale_of=chunk.learner.exploration_scale)

    def on_step(self, chunk, t, s, u, r) -> None:
        if t % self.every or t <= self.after:
            return
        if self.recorder is None:
            self._open(chunk)
        rows, batch = self.rows, chunk.batch
        xpos, xquat = batch.body_poses(rows)
        self.recorder.log_step(t, batch.sim_time, joint_angles=batch.joint_angles()[rows],
                               commands=batch.commands[rows], reward=r[rows],
                               average_reward=chunk.curve.running_average(t, rows),
                               theta=chunk.learner.theta[rows], body_pos=xpos, body_quat=xquat)

    def on_checkpoint(self, chunk, step: int) -> None:
        if self.recorder is not None:
            self.recorder.flush()

    def on_end(self, chunk) -> None:
        if self.recorder is not None:
            self.recorder.close()
