"""The training loop: K trials of a task stepped with a learner, the only place where the two meet.

:func:`train_steps` is the loop, s → act → step → learn, with the physics check, the learning
curve, the callbacks (``npgpe.training.callbacks``) and the checkpoints; :func:`train_chunk`
builds one chunk of trials from the plan, runs the loop and scores the result.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
from threadpoolctl import threadpool_limits

from npgpe.algorithms import DivergedError, is_parameter_based
from npgpe.training.callbacks import Callback, Progress, Recording
from npgpe.training.checkpoints import Checkpoints, read_checkpoint
from npgpe.training.config import Plan, RunConfig
from npgpe.training.evaluation import final_tail_start, greedy_rollout
from npgpe.training.normaliser import StateNormaliser
from npgpe.training.signals import STOP, Interrupted


class InvalidPhysicsError(RuntimeError):
    """A trial reached a physically invalid state (the task's ``check_valid``)."""

    def __init__(self, step: int, trial: int, reason: str):
        super().__init__(f"invalid physics at step {step} in trial {trial}: {reason}")
        self.step, self.trial, self.reason = step, trial, reason


class Policy:
    """One step of a learner on a controller: ``act(s) -> u`` and ``learn(r)``, for both kinds.

    Parameter-based learners (ask/tell) give w̃ and the policy applies u = ψ(s, w̃); step-based ones
    (act/learn) give u themselves.
    """

    def __init__(self, learner, controller):
        self.learner, self.controller = learner, controller
        self.parameter_based = is_parameter_based(learner)

    def act(self, s: np.ndarray) -> np.ndarray:
        if self.parameter_based:
            return self.controller(s, self.learner.ask())
        return self.learner.act(s)

    def learn(self, r: np.ndarray) -> None:
        if self.parameter_based:
            self.learner.tell(r)
        else:
            self.learner.learn(r)


class LearningCurve:
    """The average reward per window of ``config.window`` steps, w and the exploration scale at each
    window's end, and the average reward over the final 10 % of the steps."""

    KEYS = ("window_reward", "param_path", "scale_path", "tail_reward")
    WINDOWED = ("window_reward", "param_path", "scale_path")  # (K, windows, ...): padded when a run is extended
    TAIL = ("tail_reward",)  # restarted when a run is extended (its tail starts later)
    _ATTRIBUTES = {"window_reward": "reward"}

    @classmethod
    def for_plan(cls, plan: Plan, n_trials: int, n_scale: int) -> "LearningCurve":
        curve = EpisodicCurve if plan.episodic else cls
        return curve(plan.config, n_trials, plan.controller.n_params, n_scale)

    def __init__(self, config: RunConfig, n_trials: int, n_params: int, n_scale: int):
        self.window = config.window
        self.steps = config.steps
        self.reward = np.zeros((n_trials, config.n_windows))
        self.param_path = np.zeros((n_trials, config.n_windows, n_params))
        self.scale_path = np.zeros((n_trials, config.n_windows, n_scale))
        self.tail_start = final_tail_start(config.steps)
        self.tail_reward = np.zeros(n_trials)

    def add(self, t: int, r: np.ndarray, ended: np.ndarray | None = None) -> None:
        self.reward[:, t // self.window] += r  # a sum until the window closes, then its mean
        if t >= self.tail_start:
            self.tail_reward += r

    def end_step(self, t: int, learner) -> bool:
        """Close the window when t is its last step (its mean, and w and the exploration scale then);
        whether it closed."""
        if (t + 1) % self.window == 0 or t + 1 == self.steps:
            w = t // self.window
            self._close_window(w, t)
            self.param_path[:, w] = learner.mean_params
            self.scale_path[:, w] = learner.exploration_scale()
            return True
        return False

    def _close_window(self, w: int, t: int) -> None:
        """Window w's sum of rewards becomes their mean."""
        self.reward[:, w] /= t - w * self.window + 1

    def running_average(self, t: int, rows) -> np.ndarray:
        """The open window's average reward up to step t (after ``add``, before ``end_step``)."""
        w = t // self.window
        return self.reward[rows, w] / (t - w * self.window + 1)

    def final_average(self) -> np.ndarray:
        return self.tail_reward / (self.steps - self.tail_start)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {key: getattr(self, self._ATTRIBUTES.get(key, key)) for key in self.KEYS}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        current = self.state_dict()
        for key in self.KEYS:
            if np.shape(state[key]) != current[key].shape:
                raise ValueError(f"{key} has shape {np.shape(state[key])}, expected {current[key].shape}")
        for key in self.KEYS:
            setattr(self, self._ATTRIBUTES.get(key, key), np.array(state[key], dtype=current[key].dtype))


class EpisodicCurve(LearningCurve):
    """An episodic task's curve: per window the mean return of the training episodes that ended in it
    (NaN for a window in which none ended), and the mean return of the episodes that ended in the final
    10 % of the steps (NaN if none did)."""

    KEYS = ("window_reward", "param_path", "scale_path", "window_episodes", "tail_reward", "tail_episodes",
            "episode_return")
    WINDOWED = ("window_reward", "param_path", "scale_path", "window_episodes")
    TAIL = ("tail_reward", "tail_episodes")

    def __init__(self, config: RunConfig, n_trials: int, n_params: int, n_scale: int):
        super().__init__(config, n_trials, n_params, n_scale)
        self.window_episodes = np.zeros((n_trials, config.n_windows), dtype=np.int64)
        self.tail_episodes = np.zeros(n_trials, dtype=np.int64)
        self.episode_return = np.zeros(n_trials)  # of the episode each trial is in

    def add(self, t: int, r: np.ndarray, ended: np.ndarray | None = None) -> None:
        self.episode_return += r
        if ended is None or not ended.any():
            return
        w, returns = t // self.window, np.where(ended, self.episode_return, 0.0)
        self.reward[:, w] += returns
        self.window_episodes[:, w] += ended
        if t >= self.tail_start:
            self.tail_reward += returns
            self.tail_episodes += ended
        self.episode_return = np.where(ended, 0.0, self.episode_return)

    def _close_window(self, w: int, t: int) -> None:
        """Window w's sum of returns becomes their mean (NaN: no episode ended in it)."""
        count = self.window_episodes[:, w]
        self.reward[:, w] = np.where(count > 0, self.reward[:, w] / np.maximum(count, 1), np.nan)

    def running_average(self, t: int, rows) -> np.ndarray:
        """The mean return of the episodes that ended in the open window so far (NaN: none yet)."""
        w = t // self.window
        count = self.window_episodes[rows, w]
        return np.where(count > 0, self.reward[rows, w] / np.maximum(count, 1), np.nan)

    def final_average(self) -> np.ndarray:
        return np.where(self.tail_episodes > 0, self.tail_reward / np.maximum(self.tail_episodes, 1), np.nan)


@dataclass
class Chunk:
    """One worker's share of a run: its trials, their generators, learner, task trials and curve."""

    plan: Plan
    index: int
    trials: list[int]
    rngs: dict[str, list[np.random.Generator]]
    learner: Any
    batch: Any
    curve: LearningCurve
    normaliser: StateNormaliser | None = None
    last_step: int | None = None  # the step train_steps stopped at (None: it never started)

    @classmethod
    def build(cls, plan: Plan, index: int = 0, rngs: dict[str, list[np.random.Generator]] | None = None) -> "Chunk":
        """The chunk's learner, task trials and curve, on its trials' generators (``rngs``: others, one per
        trial of the chunk, e.g. copies of one trial's)."""
        trials = list(plan.chunks[index])
        rngs = plan.generators(trials) if rngs is None else rngs
        learner = plan.make_learner(rngs["learner"])
        batch = plan.make_trials(rngs["env"])
        curve = LearningCurve.for_plan(plan, len(trials), learner.exploration_scale().shape[-1])
        normaliser = StateNormaliser(len(trials), plan.controller.n_state) if plan.normalise else None
        return cls(plan, index, trials, rngs, learner, batch, curve, normaliser)

    def state(self, s: np.ndarray) -> np.ndarray:
        """The learner's state from the controller's s: normalised (the statistics updated with s
        first) when the plan says so."""
        if self.normaliser is None:
            return s
        self.normaliser.update(s)
        return self.normaliser(s)

    def restore(self, checkpoints: Checkpoints) -> int:
        """Load the checkpoint into the chunk; the step to continue from."""
        return checkpoints.restore(self.learner, self.batch, self.curve, self.rngs, self.normaliser)

    def save(self, checkpoints: Checkpoints, step: int) -> None:
        checkpoints.save(step, self.learner, self.batch, self.curve, self.rngs, self.normaliser)


def train_steps(chunk: Chunk, start: int, callbacks: list[Callback] = (),
                checkpoints: Checkpoints | None = None) -> None:
    """Steps start..steps − 1 of the chunk: s → act → step → learn. Raises DivergedError,
    InvalidPhysicsError, or Interrupted (after checkpointing) when a stop signal came."""
    config, controller, batch, curve = chunk.plan.config, chunk.plan.controller, chunk.batch, chunk.curve
    policy, episodic = Policy(chunk.learner, controller), chunk.plan.episodic
    t = start - 1  # the step it is at when it stops, for the rates (start − 1: none taken)
    try:
        for t in range(start, config.steps):
            s = chunk.state(controller.state_from_observation(batch.observe()))  # s_t (the crawler's [o_t, 1])
            u = policy.act(s)  # u_t = ψ(s_t, w̃_t), or u_t ~ π(u|s_t, θ)
            r = batch.step(u)  # r_t
            policy.learn(r)  # θ ← θ + α (r_t − b) z̃_t, or the learner's own update
            ended = batch.ended if episodic else None  # episodes that ended with this step
            if episodic and ended.any():
                chunk.learner.end_episodes(ended)
            invalid = batch.check_valid()
            if invalid is not None:
                raise InvalidPhysicsError(t + 1, chunk.trials[invalid[0]], invalid[1])
            curve.add(t, r, ended)
            for callback in callbacks:
                callback.on_step(chunk, t, s, u, r)
            if curve.end_step(t, chunk.learner):
                for callback in callbacks:
                    callback.on_window(chunk, t // config.window)
            if checkpoints is not None and (STOP.signum is not None or checkpoints.due(t)):
                for callback in callbacks:
                    callback.on_checkpoint(chunk, t + 1)
                chunk.save(checkpoints, t + 1)
            if STOP.signum is not None:  # without checkpoints too: nothing is kept, the caller says so
                raise Interrupted(STOP.signum, t + 1)
    finally:
        chunk.last_step = t


def blas_threads() -> int:
    """BLAS threads of a training process: 1, unless ``NPGPE_BLAS_THREADS`` says otherwise. The trials
    run in parallel across worker processes, and the learners' matrices (n × n at most) gain nothing
    from BLAS threads; on a busy machine OpenBLAS's waiting threads made NAC(u) on Hopper 9.7× slower
    in wall time and 16.5× in CPU (docs/RESULTS.md, tools/bench_blas_threads.py)."""
    text = os.environ.get("NPGPE_BLAS_THREADS", "1")
    try:
        threads = int(text)
    except ValueError:
        threads = 0
    if threads < 1:
        raise ValueError(f"NPGPE_BLAS_THREADS must be a positive integer, got {text!r}")
    return threads


def train_chunk(plan: Plan, index: int = 0, run_dir: Path | None = None, resume: bool = False,
                progress: Callable[[int, float], None] | None = None,
                callbacks: list[Callback] = (), catch_stop: bool | None = None) -> dict[str, Any]:
    """Train the trials of ``plan.chunks[index]``; their curves and final numbers (BLAS held to
    :func:`blas_threads` threads meanwhile).

    With a run directory, the finished state is checkpointed too (before the greedy evaluation),
    and a stop signal checkpoints the state after the current step and returns ``"interrupted"``.
    ``catch_stop`` (default: with a run directory) catches the stop signals in the main process, so that
    they stop the chunk after its current step; without a run directory nothing is checkpointed then.
    """
    with threadpool_limits(limits=blas_threads(), user_api="blas"):
        return _train_chunk(plan, index, run_dir, resume, progress, callbacks,
                            run_dir is not None if catch_stop is None else catch_stop)


def train_chunk_alone(plan: Plan, index: int = 0, run_dir: Path | None = None, resume: bool = False,
                      progress: Callable[[int, float], None] | None = None) -> list[dict[str, Any]]:
    """:func:`train_chunk`, where a trial that stops (diverges, or its physics turns invalid) stops alone:
    the chunk's other trials train again without it, from the start and without checkpoints, and end as
    they would in any batch (trial k's numbers depend on k alone: K trials in one learner equal K
    single-trial learners bit for bit), so a run's numbers do not depend on how its trials are split over
    workers. The chunk's results as parts: each stopped trial's own (its curve up to the stop, NaN
    scores), then the rest. A stop signal during such a rerun stops it after its current step, and the
    chunk is "interrupted" at the step its checkpoint holds (0: none), where a resume starts: it meets the
    same stop and trains the same rerun again. A recording goes on in the rerun (:class:`Recording`)."""
    part = train_chunk(plan, index, run_dir, resume, progress)
    parts = []
    while "interrupted" not in part and part["stopped"]:
        trials = [int(k) for k in part["trials"]]
        stop = part["stopped"]
        stopped = stop.get("trial") if "invalid_physics" not in stop else stop["invalid_physics"]["trial"]
        if stopped is None or int(stopped) not in trials or len(trials) == 1:
            break
        parts.append(_rows(part, [trials.index(int(stopped))]))
        rest = replace(plan, chunks=(tuple(k for k in trials if k != int(stopped)),))
        spent = part["train_seconds"]
        if STOP.signum is None:  # else a stop came as the last one ended (the next catching would forget it)
            recording = _recording(plan.config, index, run_dir, rest.chunks[0])
            part = train_chunk(rest, 0, None, False, progress, [] if recording is None else [recording],
                               catch_stop=run_dir is not None)
        if STOP.signum is not None or "interrupted" in part:
            return [{"trials": np.array(plan.chunks[index]), "interrupted": _checkpointed_step(plan, index, run_dir)}]
        part["train_seconds"] += spent  # one after the other, in this process
    return [*parts, part]


def _recording(config: RunConfig, index: int, run_dir: Path | None, trials) -> Recording | None:
    """The recording of a chunk's attempt (the first, or a rerun): of the run's recorded trials that are in
    it. None when the run records nothing here (no run directory, not chunk 0, or none of them left)."""
    kept = [k for k in config.record_trials if k in trials]
    return Recording(run_dir, kept) if config.record and index == 0 and run_dir is not None and kept else None


def _checkpointed_step(plan: Plan, index: int, run_dir: Path | None) -> int:
    """The step a chunk's checkpoint holds (0 when it has none)."""
    path = None if run_dir is None else Checkpoints(plan.config, index, run_dir).path
    return int(read_checkpoint(path)["step"]) if path is not None and path.exists() else 0


def _rows(part: dict[str, Any], rows: list[int]) -> dict[str, Any]:
    """A chunk's result cut to some of its trials (the per-trial arrays' rows; the rest as it is)."""
    n = len(part["trials"])
    return {key: value[rows] if isinstance(value, np.ndarray) and value.ndim and len(value) == n else value
            for key, value in part.items()}


def _train_chunk(plan, index, run_dir, resume, progress, callbacks, catch_stop) -> dict[str, Any]:
    config = plan.config
    chunk = Chunk.build(plan, index)
    checkpoints = Checkpoints(config, index, run_dir) if run_dir is not None else None
    start = chunk.restore(checkpoints) if resume and checkpoints.path.exists() else 0
    callbacks = list(callbacks)
    recording = _recording(config, index, run_dir, chunk.trials)
    if recording is not None:
        callbacks.insert(0, recording)
    if progress is not None:
        callbacks.append(Progress(progress))

    with STOP.catching(catch_stop):
        started, cpu_started = time.perf_counter(), time.process_time()
        stopped = _run_steps(chunk, start, callbacks, checkpoints)
        train_seconds = time.perf_counter() - started
        train_cpu_seconds = time.process_time() - cpu_started  # this process's CPU, all its threads
        if checkpoints is not None and not stopped and start < config.steps:
            chunk.save(checkpoints, config.steps)  # the finished state, to extend from
        if STOP.signum is not None and not stopped:
            stopped = {"interrupted": config.steps}
    if "interrupted" in stopped:
        return {"trials": np.array(chunk.trials), "interrupted": stopped["interrupted"]}
    return {**_scores(chunk, stopped, train_seconds), "train_cpu_seconds": train_cpu_seconds,
            # the agent steps taken here, all trials (a stop at step t took t + 1): the rates' denominator
            "trial_steps_trained": (0 if chunk.last_step is None else chunk.last_step + 1 - start) * len(chunk.trials)}


def _run_steps(chunk: Chunk, start: int, callbacks: list[Callback], checkpoints) -> dict[str, Any]:
    """``train_steps`` between the callbacks' start and end; what stopped it early, else {}."""
    try:
        for callback in callbacks:
            callback.on_start(chunk, start)
        train_steps(chunk, start, callbacks, checkpoints)
        return {}
    except DivergedError as error:
        trial = None if error.trial is None else int(chunk.trials[error.trial])
        return {"diverged": True, "reason": str(error) if trial is None else error.naming(trial), "trial": trial}
    except InvalidPhysicsError as error:
        return {"invalid_physics": {"step": error.step, "trial": error.trial, "reason": error.reason}}
    except Interrupted as error:
        return {"interrupted": error.step}
    finally:
        _end_all(callbacks, chunk)


def _end_all(callbacks: list[Callback], chunk: Chunk) -> None:
    """Every callback's ``on_end``, even when one raises; then the first error."""
    first = None
    for callback in callbacks:
        try:
            callback.on_end(chunk)
        except BaseException as error:  # noqa: BLE001 - re-raised below, after the others ended
            first = first or error
    if first is not None:
        raise first


def _scores(chunk: Chunk, stopped: dict[str, Any], train_seconds: float) -> dict[str, Any]:
    """The chunk's curves and scores; NaN scores for a run that stopped early (they are not final)."""
    config, n = chunk.plan.config, len(chunk.trials)
    final_params = chunk.learner.mean_params
    normaliser = chunk.normaliser.frozen() if chunk.normaliser is not None else None
    if stopped:
        greedy = final_average = np.full(n, np.nan)
    else:
        greedy = (greedy_rollout(config.task, final_params, config.greedy_steps, chunk.rngs["eval"],
                                 config.task_kwargs, normaliser=normaliser)
                  if config.greedy_steps else np.full(n, np.nan))
        final_average = chunk.curve.final_average()
    return {
        "trials": np.array(chunk.trials), "window_reward": chunk.curve.reward, "param_path": chunk.curve.param_path,
        "scale_path": chunk.curve.scale_path, "final_average_reward": final_average,
        "final_mean_params": final_params, "greedy_average_reward": greedy, "stopped": stopped,
        "hparams": chunk.learner.hparams, "train_seconds": train_seconds,
        **({"state_mean": normaliser[0], "state_std": normaliser[1]} if normaliser is not None else {}),
    }


def check_resumable(plan: Plan, run_dir: Path) -> list[int]:
    """Load every chunk's checkpoint as ``train_chunk(resume=True)`` would (CheckpointError naming the
    file if one cannot be used); the step each chunk continues from (0: no checkpoint)."""
    steps = []
    for index in range(len(plan.chunks)):
        checkpoints = Checkpoints(plan.config, index, run_dir)
        steps.append(Chunk.build(plan, index).restore(checkpoints) if checkpoints.path.exists() else 0)
    return steps
