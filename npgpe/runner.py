"""Steps K trials of a task with a learner: the only place where tasks and learners meet.

The task's batched trials (``tasks.make_trials``: K copies stepped in one call, bit for bit equal
to its dm_control environment) and the learner (``make_learner``) meet in :func:`run_chunk`'s
loop: s → act → step → learn, with the window statistics, the physics check, recording,
checkpoints and progress as small named pieces it calls. :func:`run` splits the trials over
worker processes and merges their curves.

Seeds: ``SeedSequence(seed).spawn(K)`` gives one child per trial, and each child spawns the
trial's learner, environment and evaluation generators. A trial's numbers depend only on its
own child, so the result is the same bytes for any number of workers.

Faults: a checkpoint that cannot be used raises :class:`CheckpointError` (naming the file) before
any training; a failed write raises ``OSError`` naming the file, leaving every file written before
intact (checkpoints are replaced atomically); SIGTERM or SIGINT during training writes a
checkpoint at the end of the current step and raises :class:`Interrupted`, from which ``resume``
continues bit for bit. A run with a run directory also checkpoints its finished state, from which
a longer run can be continued (:func:`extension_problem` says when that is exact).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
import traceback
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

import tasks
from npgpe import controllers as controllers_module
from npgpe.learners import DivergedError, is_parameter_based, make_learner

#: Version of the checkpoint layout; a checkpoint of another version is refused, not misread.
CHECKPOINT_FORMAT = 2


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: the message names the file and what is wrong."""


class WorkerDied(RuntimeError):
    """A worker process ended without its result: killed (the out-of-memory killer's SIGKILL) or crashed."""

    def __init__(self, trials, exitcode: int | None, run_dir=None):
        how = (f"killed by {signal.Signals(-exitcode).name}" if exitcode is not None and exitcode < 0
               else f"exit status {exitcode}")
        if exitcode == -signal.SIGKILL:
            how += ", perhaps by the out-of-memory killer"
        trials = list(trials)
        where = (f"the checkpoints in {Path(run_dir) / 'checkpoints'} hold the work done; continue with the same "
                 f"arguments and --resume" if run_dir is not None else "nothing was checkpointed (no run directory)")
        which = f"trial {trials[0]}" if len(trials) == 1 else f"trials {trials[0]}–{trials[-1]}"
        super().__init__(f"the worker training {which} ended without its result ({how}); {where}")
        self.trials, self.exitcode = trials, exitcode


class Interrupted(Exception):
    """Training stopped by a signal after writing a checkpoint at ``step``; ``--resume`` continues it."""

    def __init__(self, signum: int, step: int):
        super().__init__(f"stopped by {signal.Signals(signum).name} after step {step}")
        self.signum, self.step = signum, step


class InvalidPhysicsError(RuntimeError):
    """A trial reached a physically invalid state (the task's ``check_valid``)."""

    def __init__(self, step: int, trial: int, reason: str):
        super().__init__(f"invalid physics at step {step} in trial {trial}: {reason}")
        self.step, self.trial, self.reason = step, trial, reason


# ----------------------------------------------------------------------------- configuration
@dataclass
class RunConfig:
    """Everything needed to rerun a run (written as config.json)."""

    task: str
    agent: str
    steps: int
    trials: int = 1
    seed: int = 0
    hparams: dict[str, Any] = field(default_factory=dict)
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    record: bool = False
    record_trials: list[int] = field(default_factory=lambda: [0])
    record_every: int = 1
    checkpoint_every: int = 0
    workers: int = 1
    window: int = 0  # steps per learning-curve point; 0 = steps // 100
    greedy_steps: int = -1  # steps of the greedy evaluation; -1 = the task's default, 0 = none

    def __post_init__(self):
        spec = tasks.get(self.task)
        for name in ("steps", "trials", "record_every", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name.replace('_', '-')} must be a positive integer, got {value!r}")
        for name in ("checkpoint_every", "window", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name.replace('_', '-')} must be a non-negative integer, got {value!r}")
        if isinstance(self.greedy_steps, bool) or not isinstance(self.greedy_steps, int) or self.greedy_steps < -1:
            raise ValueError(f"greedy-steps must be a non-negative integer, got {self.greedy_steps!r}")
        if self.greedy_steps == -1:
            self.greedy_steps = spec.greedy_steps
        if self.window == 0:
            self.window = max(1, self.steps // 100)
        self.workers = min(self.workers, self.trials)
        bad = [k for k in self.record_trials if not 0 <= k < self.trials]
        if bad:
            raise ValueError(f"record-trials {bad} outside 0..{self.trials - 1}")
        spec.resolve_options(self.task_kwargs)  # unknown keys and bad values raise here

    @property
    def n_windows(self) -> int:
        return math.ceil(self.steps / self.window)

    def chunks(self) -> list[list[int]]:
        """Trial indices per worker; the recorded trials all go to chunk 0."""
        order = list(dict.fromkeys(self.record_trials if self.record else [])) + [
            k for k in range(self.trials) if not (self.record and k in self.record_trials)]
        bounds = np.linspace(0, self.trials, self.workers + 1).round().astype(int)
        return [sorted(order[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


STREAMS = ("learner", "env", "eval")


def trial_generators(seed: int, trials: list[int], n_trials: int) -> dict[str, list[np.random.Generator]]:
    """The learner, environment and evaluation generators of the given trials."""
    children = np.random.SeedSequence(seed).spawn(n_trials)
    streams = [children[k].spawn(len(STREAMS)) for k in trials]
    return {name: [np.random.Generator(np.random.PCG64(s[i])) for s in streams] for i, name in enumerate(STREAMS)}


# ----------------------------------------------------------------------------- evaluation
def greedy_rollout(task: str, params: np.ndarray, steps: int, rngs: list[np.random.Generator],
                   task_kwargs: dict[str, Any] | None = None, transient: int = 0) -> np.ndarray:
    """Mean reward per step of the mean controller u = ψ(s, w) (no exploration) from the initial state,
    one row of ``params`` (K, n) per trial, trial k's randomness drawn from ``rngs[k]``; the first
    ``transient`` steps are run but not counted."""
    controller = controllers_module.for_task(task)
    params = np.asarray(params, dtype=float)
    if params.ndim != 2 or params.shape[1] != controller.n_params:
        raise ValueError(f"params must have shape (K, {controller.n_params}) or ({controller.n_params},), "
                         f"got {params.shape}")
    batch = tasks.make_trials(task, rngs, task_kwargs)
    total = np.zeros(len(params))
    for t in range(transient + steps):
        r = batch.step(controller(controller.state_from_observation(batch.observe()), params))
        if t >= transient:
            total += r
    return total / steps


def evaluate(task: str, params, steps: int | None = None, seed: int = 0,
             task_kwargs: dict[str, Any] | None = None) -> np.ndarray:
    """The greedy mean reward per step of controller parameters ``params`` ((n,) or (K, n)) on ``task``.

    Row k uses trial k's evaluation stream of ``seed`` (as a training run with that seed does), so a
    run's ``greedy_average_reward`` is ``evaluate(task, final_mean_params, greedy_steps, seed)``.
    ``steps`` defaults to the task's ``greedy_steps``. Returns (K,) (a 0-d array for (n,) params).
    """
    params = np.asarray(params, dtype=float)
    single = params.ndim == 1
    rows = params[None] if single else params
    if not np.all(np.isfinite(rows)):
        raise ValueError("params must be finite")
    steps = tasks.get(task).greedy_steps if steps is None else steps
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    rngs = trial_generators(seed, list(range(len(rows))), len(rows))["eval"]
    values = greedy_rollout(task, rows, int(steps), rngs, task_kwargs)
    return values[0] if single else values


# ----------------------------------------------------------------------------- the loop's pieces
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


class WindowStats:
    """The learning curve: the average reward per window of ``config.window`` steps, w and the exploration
    scale at each window's end, and the average reward over the last 10 % of the steps."""

    def __init__(self, config: RunConfig, n_trials: int, n_params: int, n_scale: int):
        self.window = config.window
        self.steps = config.steps
        self.reward = np.zeros((n_trials, config.n_windows))
        self.param_path = np.zeros((n_trials, config.n_windows, n_params))
        self.scale_path = np.zeros((n_trials, config.n_windows, n_scale))
        self.tail_start = config.steps - max(1, config.steps // 10)
        self.tail_reward = np.zeros(n_trials)

    def add(self, t: int, r: np.ndarray) -> None:
        self.reward[:, t // self.window] += r  # a sum until the window closes, then its mean
        if t >= self.tail_start:
            self.tail_reward += r

    def end_step(self, t: int, learner) -> None:
        """Close the window when t is its last step: its mean, and w and the exploration scale then."""
        if (t + 1) % self.window == 0 or t + 1 == self.steps:
            w = t // self.window
            self.reward[:, w] /= t - w * self.window + 1
            self.param_path[:, w] = learner.mean_params
            self.scale_path[:, w] = learner.exploration_scale()

    def running_average(self, t: int, rows) -> np.ndarray:
        """The open window's average reward up to step t (after ``add``, before ``end_step``)."""
        w = t // self.window
        return self.reward[rows, w] / (t - w * self.window + 1)

    def final_average(self) -> np.ndarray:
        return self.tail_reward / (self.steps - self.tail_start)

    KEYS = ("window_reward", "param_path", "scale_path", "tail_reward")

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"window_reward": self.reward, "param_path": self.param_path, "scale_path": self.scale_path,
                "tail_reward": self.tail_reward}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        for key, current in zip(self.KEYS, (self.reward, self.param_path, self.scale_path, self.tail_reward)):
            if np.shape(state[key]) != current.shape:
                raise ValueError(f"{key} has shape {np.shape(state[key])}, expected {current.shape}")
        self.reward, self.param_path, self.scale_path, self.tail_reward = (
            np.array(state[key], dtype=float) for key in self.KEYS)


@contextlib.contextmanager
def writing(path: Path):
    """Re-raise an OSError as one naming ``path``, the file being written: a full disk inside ``np.savez``
    names no file, and a failed temporary file or directory is reported as the file it was for."""
    try:
        yield
    except OSError as error:
        raise OSError(error.errno, error.strerror or str(error), str(path)) from None


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with writing(path), open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------- stopping on a signal
#: The signals that make training checkpoint and stop: SIGINT and SIGTERM in the main process; in a
#: pool worker SIGINT (Ctrl-C reaches the whole process group) and SIGUSR1 (the parent forwards its
#: signal so), SIGTERM staying the parent's way to end a worker.
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_stop_signal: int | None = None
_in_worker = False  # a pool worker: its handlers are set (and a stop may have come) before run_chunk


def _request_stop(signum, frame) -> None:
    global _stop_signal
    _stop_signal = signum


@contextlib.contextmanager
def _stopping_on_signals(active: bool = True):
    """While inside, the stop signals only set ``_stop_signal`` (read at each step's end)."""
    global _stop_signal
    if not active or threading.current_thread() is not threading.main_thread():
        yield
        return
    if not _in_worker:
        _stop_signal = None
    previous = {s: signal.signal(s, _request_stop) for s in _STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def checkpoint_path(run_dir: Path, chunk: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"chunk-{chunk}.npz"


class Checkpoints:
    """A chunk's checkpoint file: every array of the learner, the trials, the curve and the generators,
    with the checkpoint format and the run's config; written atomically (a crash leaves the last one)."""

    def __init__(self, config: RunConfig, chunk: int, run_dir: Path):
        self.config, self.chunk = config, chunk
        self.path = checkpoint_path(run_dir, chunk)

    def due(self, t: int) -> bool:
        """Whether to checkpoint after step t: every ``checkpoint_every`` steps, and at once when a stop
        signal came (``save`` then raises :class:`Interrupted`)."""
        if _stop_signal is not None:
            self._stopping = True
            return True
        every = self.config.checkpoint_every
        return bool(every) and (t + 1) % every == 0 and t + 1 < self.config.steps

    _stopping = False

    def _arrays(self, step: int, learner, batch, stats: WindowStats, rngs) -> dict[str, np.ndarray]:
        arrays = {"format": np.array(CHECKPOINT_FORMAT), "config": np.array(json.dumps(self.config.to_json())),
                  "step": np.array(step), "rngs": np.array(_rng_states(rngs))}
        arrays.update({f"stats/{k}": v for k, v in stats.state_dict().items()})
        arrays.update({f"learner/{k}": v for k, v in learner.state_dict().items()})
        arrays.update({f"trials/{k}": v for k, v in batch.get_state().items()})
        return arrays

    def save(self, step: int, learner, batch, stats: WindowStats, rngs) -> None:
        """Write the checkpoint of the state after ``step`` steps; then raise Interrupted if ``due`` said
        so for a stop signal."""
        with writing(self.path):
            self.path.parent.mkdir(exist_ok=True)
        _atomic_savez(self.path, self._arrays(step, learner, batch, stats, rngs))
        if self._stopping:
            raise Interrupted(_stop_signal, step)

    def restore(self, learner, batch, stats: WindowStats, rngs) -> int:
        """Load the checkpoint into the pieces; the step to continue from. CheckpointError if unusable.

        Every array a checkpoint of this run holds must be there with its shape and kind, and nothing
        else. A checkpoint of a shorter run (``config.steps`` larger than its own) is extended: its
        curve arrays are padded with the windows still to come, and its tail sum starts over, as the
        longer run's tail starts later (:func:`extension_problem` refuses what that would not give
        bit for bit).
        """
        path = self.path
        arrays = read_checkpoint(path)
        try:
            stored = json.loads(str(arrays["config"]))
            differ = _differing_keys(stored, self.config.to_json(), ignore=RESUMABLE_KEYS)
            if differ:
                raise CheckpointError(f"checkpoint {path} belongs to another run (differs in {', '.join(differ)})")
            horizon = stored["steps"]
            step = int(arrays["step"])
            if not 0 < step <= min(horizon, self.config.steps):
                raise ValueError(f"step {step} outside 1..{min(horizon, self.config.steps)}")
            problem = extension_problem(stored, step, self.config)
            if problem is not None:
                raise CheckpointError(f"checkpoint {path}: {problem}")
            n_windows = math.ceil(horizon / stored["window"])
            expected = self._arrays(0, learner, batch, stats, rngs)
            for key in stats.KEYS[:3]:  # their window axis has the stored run's length
                expected[f"stats/{key}"] = expected[f"stats/{key}"][:, :n_windows]
            _check_arrays(path, arrays, expected,
                          any_shape={f"learner/{key}" for key in getattr(learner, "variable_shape_state", ())})
            state = {k[len("stats/"):]: v for k, v in arrays.items() if k.startswith("stats/")}
            if horizon != self.config.steps:
                for key, current in zip(stats.KEYS[:3], (stats.reward, stats.param_path, stats.scale_path)):
                    state[key] = np.concatenate([state[key], np.zeros_like(current[:, n_windows:])], axis=1)
                state["tail_reward"] = np.zeros_like(state["tail_reward"])
            stats.load_state_dict(state)
            learner.load_state_dict({k[len("learner/"):]: v for k, v in arrays.items() if k.startswith("learner/")})
            batch.set_state({k[len("trials/"):]: v for k, v in arrays.items() if k.startswith("trials/")})
            _set_rng_states(rngs, str(arrays["rngs"]))
        except CheckpointError:
            raise
        except (KeyError, ValueError, TypeError, IndexError) as error:
            raise CheckpointError(f"checkpoint {path} does not fit this run: {_reason(error)}") from None
        return step


def read_checkpoint(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the checkpoint file ``path`` of this format; CheckpointError naming what is wrong."""
    try:
        with open(path, "rb") as f:
            head = f.read(6)
        if not zipfile.is_zipfile(path):
            raise CheckpointError(f"checkpoint {path} " + (
                "is truncated (its zip directory is missing)" if head.startswith(b"PK\x03\x04") else
                "holds one .npy array, not an npz archive" if head == b"\x93NUMPY" else "is not an npz file"))
        with np.load(path, allow_pickle=False) as saved:
            arrays = {k: saved[k] for k in saved.files}
    except CheckpointError:
        raise
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise CheckpointError(f"checkpoint {path} cannot be read ({_reason(error)}): it is damaged") from None
    fmt = arrays.get("format")
    if fmt is None or fmt.shape != () or fmt.dtype.kind not in "iu" or int(fmt) != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {None if fmt is None else fmt.tolist()}, "
                              f"this version reads format {CHECKPOINT_FORMAT}")
    for key in ("config", "step"):
        if key not in arrays or arrays[key].shape != ():
            raise CheckpointError(f"checkpoint {path} lacks its {key}")
    try:
        stored = json.loads(str(arrays["config"]))
        int(stored["steps"]), int(stored["window"]), int(arrays["step"])
    except (ValueError, TypeError, KeyError):
        raise CheckpointError(f"checkpoint {path} has an unreadable config or step") from None
    return arrays


def _check_arrays(path: Path, arrays: dict[str, np.ndarray], expected: dict[str, np.ndarray],
                  any_shape: set[str] = frozenset()) -> None:
    """Every expected array there with its shape and dtype kind, and nothing else; the arrays named in
    ``any_shape`` (a learner's ``variable_shape_state``, e.g. a pickled pycma strategy) may have any shape."""
    missing, extra = sorted(set(expected) - set(arrays)), sorted(set(arrays) - set(expected))
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the array{'s' * (len(missing) > 1)} {', '.join(missing)}")
    if extra:
        raise CheckpointError(f"checkpoint {path} has unexpected array{'s' * (len(extra) > 1)} {', '.join(extra)}")
    for key, want in expected.items():
        got = arrays[key]
        if got.shape != np.shape(want) and key not in any_shape:
            raise CheckpointError(f"checkpoint {path}: {key} has shape {got.shape}, expected {np.shape(want)}")
        if got.dtype.kind != np.asarray(want).dtype.kind:
            raise CheckpointError(f"checkpoint {path}: {key} has dtype {got.dtype}, expected {np.asarray(want).dtype}")


def extension_problem(stored: dict[str, Any], step: int, config: RunConfig) -> str | None:
    """Why continuing a run of ``stored["steps"]`` steps, checkpointed after ``step``, to ``config.steps``
    would not give the bytes of a run started with ``config.steps``; None when it would.

    The curve is built by sequential sums, so an extension is exact under a rule, not an approximation:
    the window must stay the same (the default steps // 100 changes with the horizon: pass --window
    with the stored window), the window open at the checkpoint must not have been closed early (a
    finished run whose steps are not a multiple of its window), and the final average over the last
    10 % of ``config.steps`` must start at or after ``step`` (it is summed step by step from there;
    the steps before are not stored). A run is never shortened.
    """
    horizon, window = int(stored["steps"]), int(stored["window"])
    if config.steps == horizon:
        return None
    if config.steps < horizon:
        return f"--steps {config.steps} is smaller than the run's {horizon}: a run can be extended, not shortened"
    if config.window != window:
        return (f"extending to {config.steps} steps would change the learning-curve window from {window} to "
                f"{config.window} steps; pass --window {window} to extend exactly")
    if step == horizon and horizon % window:
        return (f"the run's last window (steps {horizon - horizon % window + 1}..{horizon}) was closed short; "
                f"only a run whose steps are a multiple of its window ({window}) can be extended")
    tail_start = config.steps - max(1, config.steps // 10)
    if tail_start < step:
        enough = next(n for n in itertools.count(config.steps) if n - max(1, n // 10) >= step)
        return (f"the final average over the last 10 % of {config.steps} steps would begin at step "
                f"{tail_start + 1}, before step {step + 1} where the run continues; extend to --steps {enough} "
                f"or more")
    return None


#: Config keys a resumed run may change: extending the horizon, and how it is run and recorded.
RESUMABLE_KEYS = ("steps", "window", "workers", "checkpoint_every", "record", "record_trials", "record_every",
                  "greedy_steps")


def _differing_keys(a: dict[str, Any], b: dict[str, Any], ignore=()) -> list[str]:
    return [k for k in sorted(set(a) | set(b)) if k not in ignore and a.get(k) != b.get(k)]


def _reason(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[-1] if text else type(error).__name__


def _rng_states(rngs: dict[str, list[np.random.Generator]]) -> str:
    return json.dumps({name: [g.bit_generator.state for g in gens] for name, gens in rngs.items()})


def _set_rng_states(rngs: dict[str, list[np.random.Generator]], text: str) -> None:
    states = json.loads(text)
    for name, gens in rngs.items():
        if len(states[name]) != len(gens):
            raise ValueError(f"{len(states[name])} {name} generators stored, {len(gens)} needed")
        for g, state in zip(gens, states[name]):
            g.bit_generator.state = state


def _open_recorder(config: RunConfig, run_dir: Path, start: int, batch, controller, learner):
    from npgpe.recording import Recorder

    existing = sorted(run_dir.glob("run*.rrd"))
    path = run_dir / ("run.rrd" if start == 0 or not existing else f"run-{len(existing)}.rrd")
    return Recorder(path, recording_id=f"npgpe-{config.task}-{config.agent}-seed{config.seed}",
                    model=batch.model, trials=list(config.record_trials), joint_names=batch.joint_names,
                    param_shape=(controller.n_controls, controller.n_state),
                    exploration_scale_of=learner.exploration_scale)


def _record_step(recorder, t: int, rows, batch, learner, r: np.ndarray, stats: WindowStats) -> None:
    xpos, xquat = batch.body_poses(rows)
    recorder.log_step(t, batch.sim_time, joint_angles=batch.joint_angles()[rows], commands=batch.commands[rows],
                      reward=r[rows], average_reward=stats.running_average(t, rows), theta=learner.theta[rows],
                      body_pos=xpos, body_quat=xquat)


class _Progress:
    """Calls ``progress(steps, mean_reward)`` every ``every`` steps and once at the end."""

    def __init__(self, progress, every: int = 200):
        self.progress, self.every, self.n, self.reward_sum = progress, every, 0, 0.0

    def tick(self, r: np.ndarray) -> None:
        if self.progress is None:
            return
        self.n += 1
        self.reward_sum += float(r.mean())
        if self.n == self.every:
            self.close()

    def close(self) -> None:
        if self.progress is not None and self.n:
            self.progress(self.n, self.reward_sum / self.n)
            self.n, self.reward_sum = 0, 0.0


# ----------------------------------------------------------------------------- one chunk
def run_chunk(config: RunConfig, chunk: int, run_dir: Path | None = None, resume: bool = False,
              progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Train the trials of ``config.chunks()[chunk]``; returns their curves and final numbers.

    With a run directory, the finished state is checkpointed too (before the greedy evaluation),
    and a stop signal checkpoints the state after the current step and returns ``"interrupted"``.
    """
    trials, rngs, controller, learner, batch, stats = _chunk_pieces(config, chunk)
    policy = Policy(learner, controller)
    checkpoints = Checkpoints(config, chunk, run_dir) if run_dir is not None else None
    start = checkpoints.restore(learner, batch, stats, rngs) if resume and checkpoints.path.exists() else 0
    record_rows = [trials.index(k) for k in config.record_trials] if config.record and chunk == 0 else []
    recorder = _open_recorder(config, run_dir, start, batch, controller, learner) if record_rows else None
    meter = _Progress(progress)

    with _stopping_on_signals(checkpoints is not None):
        started = time.perf_counter()
        stopped = _train_steps(config, start, trials, controller, learner, batch, policy, stats, rngs,
                               checkpoints, recorder, record_rows, meter)
        train_seconds = time.perf_counter() - started
        if checkpoints is not None and not stopped and start < config.steps:
            checkpoints.save(config.steps, learner, batch, stats, rngs)  # the finished state, to extend from
        if _stop_signal is not None and not stopped:
            stopped = {"interrupted": config.steps}
    if "interrupted" in stopped:
        return {"trials": np.array(trials), "interrupted": stopped["interrupted"]}

    final_params = learner.mean_params
    if stopped:  # the numbers of a run that stopped early are not final: NaN, not a partial mean
        greedy = final_average = np.full(len(trials), np.nan)
    else:
        greedy = (greedy_rollout(config.task, final_params, config.greedy_steps, rngs["eval"], config.task_kwargs)
                  if config.greedy_steps else np.full(len(trials), np.nan))
        final_average = stats.final_average()
    return {
        "trials": np.array(trials), "window_reward": stats.reward, "param_path": stats.param_path,
        "scale_path": stats.scale_path, "final_average_reward": final_average,
        "final_mean_params": final_params, "greedy_average_reward": greedy, "stopped": stopped,
        "hparams": learner.hparams, "train_seconds": train_seconds,
    }


def _chunk_pieces(config: RunConfig, chunk: int):
    """The trials of chunk ``chunk``, their generators, the controller, learner, task trials and curve."""
    trials = config.chunks()[chunk]
    rngs = trial_generators(config.seed, trials, config.trials)
    controller = controllers_module.for_task(config.task)
    learner = make_learner(config.agent, controller, rngs["learner"], task=config.task, **config.hparams)
    batch = tasks.make_trials(config.task, rngs["env"], config.task_kwargs)
    stats = WindowStats(config, len(trials), controller.n_params, learner.exploration_scale().shape[-1])
    return trials, rngs, controller, learner, batch, stats


def check_resumable(config: RunConfig, run_dir: Path) -> list[int]:
    """Load every chunk's checkpoint as ``run_chunk(resume=True)`` would (CheckpointError naming the file
    if one cannot be used); the step each chunk continues from (0: no checkpoint)."""
    steps = []
    for chunk in range(len(config.chunks())):
        trials, rngs, controller, learner, batch, stats = _chunk_pieces(config, chunk)
        checkpoints = Checkpoints(config, chunk, run_dir)
        steps.append(checkpoints.restore(learner, batch, stats, rngs) if checkpoints.path.exists() else 0)
    return steps


def _train_steps(config, start, trials, controller, learner, batch, policy, stats, rngs, checkpoints, recorder,
                 record_rows, meter) -> dict[str, Any]:
    """Steps start..config.steps − 1: s → act → step → learn; what stopped them early, else {}."""
    stopped: dict[str, Any] = {}
    try:
        for t in range(start, config.steps):
            s = controller.state_from_observation(batch.observe())
            u = policy.act(s)
            r = batch.step(u)
            policy.learn(r)
            invalid = batch.check_valid()
            if invalid is not None:
                raise InvalidPhysicsError(t + 1, trials[invalid[0]], invalid[1])
            stats.add(t, r)
            if recorder is not None and t % config.record_every == 0:
                _record_step(recorder, t, record_rows, batch, learner, r, stats)
            stats.end_step(t, learner)
            meter.tick(r)
            if checkpoints is not None and checkpoints.due(t):
                if recorder is not None:
                    recorder.flush()
                checkpoints.save(t + 1, learner, batch, stats, rngs)
    except DivergedError as error:
        stopped = {"diverged": True, "reason": str(error)}
    except InvalidPhysicsError as error:
        stopped = {"invalid_physics": {"step": error.step, "trial": error.trial, "reason": error.reason}}
    except Interrupted as error:
        stopped = {"interrupted": error.step}
    finally:
        try:
            if recorder is not None:
                recorder.close()
        finally:
            meter.close()
    return stopped


# ----------------------------------------------------------------------------- all chunks
_PROGRESS = None


def _init_worker(counter):
    global _PROGRESS, _STOP_SIGNALS, _in_worker
    _PROGRESS = counter
    _in_worker = True
    _STOP_SIGNALS = (signal.SIGINT, signal.SIGUSR1)
    for s in _STOP_SIGNALS:
        signal.signal(s, _request_stop)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent's way to end a worker outright
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGUSR1])  # blocked by the parent until now


def _worker_main(send, counter, args) -> None:
    """A worker process: one chunk, its result (or its exception) sent back through ``send``."""
    _init_worker(counter)
    try:
        message = ("result", _worker(args))
    except BaseException as error:  # noqa: BLE001 - every failure crosses to the parent
        if not isinstance(error, (ValueError, OSError, KeyboardInterrupt)):
            error.add_note("in the worker process:\n" + "".join(traceback.format_exception(error)).rstrip())
        message = ("error", error)
    try:
        send.send(message)
    except Exception as unpicklable:  # noqa: BLE001 - an exception that does not pickle goes as its text
        send.send(("error", RuntimeError(f"{message[1]!r} (not picklable: {unpicklable})")))
    finally:
        send.close()


def _forward_stop(signum, frame) -> None:
    """The parent's handler: stop, and have every worker checkpoint and stop."""
    _request_stop(signum, frame)
    _stop_workers(multiprocessing.active_children(), checkpointing=True)


def _worker(args):
    config, chunk, run_dir, resume, report = args
    chunk_trials = len(config.chunks()[chunk])

    def progress(n, mean_reward):  # counts trial-steps, summed over the workers
        with _PROGRESS.get_lock():
            _PROGRESS.value += n * chunk_trials

    return run_chunk(config, chunk, run_dir, resume, progress if report else None)


def run(config: RunConfig, run_dir: Path | None = None, resume: bool = False,
        progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Train every trial, split over ``config.workers`` processes; merge curves in trial order.

    ``progress(trial_steps, mean_reward)`` is called now and then with the trial-steps done since
    the last call (mean_reward is NaN when the workers report it). A resumed run first loads every
    checkpoint here (CheckpointError before any step). SIGTERM or SIGINT during training (with a run
    directory) checkpoints every chunk after its current step and raises :class:`Interrupted`; a worker
    process that dies (SIGKILL) stops the others the same way and raises :class:`WorkerDied`.
    """
    global _stop_signal
    _stop_signal = None
    started = time.perf_counter()
    n_chunks = len(config.chunks())
    if resume and run_dir is not None:
        check_resumable(config, run_dir)
    if n_chunks == 1:
        parts = [run_chunk(config, 0, run_dir, resume,
                           None if progress is None else lambda n, reward: progress(n * config.trials, reward))]
        signum = _stop_signal
    else:
        parts, signum = _run_pool(config, n_chunks, run_dir, resume, progress)
    interrupted = [int(p["interrupted"]) for p in parts if "interrupted" in p]
    if interrupted or signum is not None:
        raise Interrupted(signum or signal.SIGINT, min(interrupted or [config.steps]))
    wall = time.perf_counter() - started

    order = np.argsort(np.concatenate([p["trials"] for p in parts]))
    merged = {key: np.concatenate([p[key] for p in parts])[order]
              for key in ("window_reward", "param_path", "scale_path", "final_average_reward",
                          "final_mean_params", "greedy_average_reward")}
    stops = [p["stopped"] for p in parts if p["stopped"]]
    merged["diverged"] = any(stop.get("diverged", False) for stop in stops)
    invalid = [stop["invalid_physics"] for stop in stops if "invalid_physics" in stop]
    # the earliest, as one chunk of all the trials would have stopped there
    merged["invalid_physics"] = min(invalid, key=lambda v: (v["step"], v["trial"])) if invalid else None
    merged["stop_reason"] = next((stop.get("reason") or stop["invalid_physics"]["reason"] for stop in stops), None)
    merged["hparams"] = parts[0]["hparams"]
    merged["wall_seconds"] = wall
    merged["train_seconds"] = max(p["train_seconds"] for p in parts)  # the chunks train side by side
    merged["steps_axis"] = np.minimum(np.arange(1, config.n_windows + 1) * config.window, config.steps)
    return merged


def _run_pool(config: RunConfig, n_chunks: int, run_dir, resume: bool, progress):
    """The chunks' results from one forked worker process per chunk, and the stop signal this process
    got (or None).

    Each worker sends its result, or its exception, through its own pipe; the parent waits on the
    pipes, so a worker that ends without sending (killed, e.g. by the out-of-memory killer) is seen
    at once: the other workers are asked to checkpoint and stop (SIGUSR1), and :class:`WorkerDied`
    is raised (without a run directory they are ended instead). A worker's exception stops the others
    the same way, then is raised here.
    (A ``multiprocessing.Pool`` would wait for ever for a task whose worker was killed.) Fork, not
    spawn: learners and tasks registered at run time carry over. SIGUSR1 stays blocked while the
    workers start, so a forwarded stop waits for their handler."""
    global _stop_signal
    context = multiprocessing.get_context("fork")
    counter = context.Value("q", 0)
    _stop_signal = None
    workers: list[tuple[multiprocessing.process.BaseProcess, Any]] = []
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGUSR1])
    try:
        for chunk in range(n_chunks):
            receive, send = context.Pipe(duplex=False)
            process = context.Process(target=_worker_main, daemon=True, name=f"npgpe-chunk-{chunk}",
                                      args=(send, counter, (config, chunk, run_dir, resume, progress is not None)))
            process.start()
            send.close()  # the worker's end; closed here before the next fork so that EOF means "ended"
            workers.append((process, receive))
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGUSR1])
    forwarding = threading.current_thread() is threading.main_thread() and run_dir is not None
    previous = {s: signal.signal(s, _forward_stop) for s in _STOP_SIGNALS} if forwarding else {}
    parts: list[dict | None] = [None] * n_chunks
    failure: BaseException | None = None
    waited = False
    try:
        waiting = {receive: chunk for chunk, (_, receive) in enumerate(workers)}
        seen = 0
        while waiting:
            for receive in multiprocessing.connection.wait(list(waiting), timeout=0.2):
                chunk = waiting.pop(receive)
                try:
                    kind, value = receive.recv()
                except EOFError:  # the process ended without a word
                    process = workers[chunk][0]
                    process.join()
                    kind, value = "error", WorkerDied(config.chunks()[chunk], process.exitcode, run_dir)
                if kind == "result":
                    parts[chunk] = value
                    continue
                if failure is None:
                    failure = value
                    _stop_workers([p for p, receive in workers if receive in waiting], run_dir is not None)
            if progress is not None and counter.value > seen:
                progress(counter.value - seen, float("nan"))
                seen = counter.value
        waited = True
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for process, receive in workers:
            receive.close()
            if not waited and process.is_alive():  # this process is leaving on an exception of its own
                process.terminate()
            process.join()
    if failure is not None:
        raise failure
    return parts, _stop_signal


def _stop_workers(processes, checkpointing: bool) -> None:
    """Ask workers to checkpoint after their current step and return (their SIGUSR1 handler); without a
    run directory there is nothing to keep, and they are ended (SIGTERM)."""
    for process in processes:
        with contextlib.suppress(ProcessLookupError):
            if checkpointing:
                os.kill(process.pid, signal.SIGUSR1)
            else:
                process.terminate()
