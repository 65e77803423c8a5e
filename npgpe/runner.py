"""Steps K trials of a task with a learner: the only place where tasks and learners meet.

One :class:`TrialBatch` per task advances all K trials per call, reusing the task's pure
observation / action / reward functions from ``tasks/``. :func:`run_chunk` trains one chunk of
trials (a worker's share) for ``steps`` agent steps with optional checkpoints and recording;
:func:`run` splits the trials over worker processes and merges their curves.

Seeds: ``SeedSequence(seed).spawn(K)`` gives one child per trial, and each child spawns the
trial's learner, environment and evaluation generators. A trial's numbers depend only on its
own child, so the result is the same bytes for any number of workers.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from npgpe import controllers as controllers_module
from npgpe.learners import DivergedError, make_learner

TASKS = ("crawler", "lqr")
TASK_KEYS = {  # --set keys that belong to the task rather than to the learner
    "crawler": {"model": str},
    "lqr": {},
}
GREEDY_STEPS = {"crawler": 500, "lqr": 2000}


# ----------------------------------------------------------------------------- trial batches
class CrawlerTrials:
    """K copies of the crawler's MjData, stepped with the servo targets held for one control period."""

    def __init__(self, rngs: list[np.random.Generator], model: str | None = None):
        from tasks import crawler

        self._crawler = crawler
        self.model = crawler.load_model(model)
        self.datas = [mujoco.MjData(self.model) for _ in rngs]
        crawler.reset_data(self.model, self.datas[0])  # deterministic: settle once, copy to the rest
        for data in self.datas[1:]:
            mujoco.mj_copyData(data, self.model, self.datas[0])
        self.n_substeps = crawler.n_substeps(self.model)
        self.control_period = crawler.CONTROL_PERIOD
        self.joint_names = [self.model.joint(int(j)).name for j in crawler.arm_joint_ids(self.model)]
        self._arm_qpos = crawler.arm_qpos_addresses(self.model)
        self._poses = [(d.xpos, d.xquat) for d in self.datas]  # live views into each MjData
        self.qpos = np.stack([d.qpos for d in self.datas])
        self.commands = np.zeros((len(rngs), len(self.joint_names)))

    def observe(self) -> np.ndarray:
        return self._crawler.joint_observation(self.model, self.qpos)

    def step(self, u: np.ndarray) -> np.ndarray:
        ctrl = self._crawler.action_to_ctrl(self.model, u)
        x_before = self._crawler.torso_x(self.qpos).copy()
        for k, data in enumerate(self.datas):
            data.ctrl[:] = ctrl[k]
            mujoco.mj_step(self.model, data, nstep=self.n_substeps)
            self.qpos[k] = data.qpos
        self.commands = ctrl
        return self._crawler.forward_reward(x_before, self._crawler.torso_x(self.qpos))

    @property
    def sim_time(self) -> float:
        return float(self.datas[0].time)

    def joint_angles(self) -> np.ndarray:
        return self.qpos[:, self._arm_qpos]

    def body_poses(self, trials: list[int]) -> tuple[np.ndarray, np.ndarray]:
        return (np.stack([self._poses[k][0] for k in trials]),
                np.stack([self._poses[k][1] for k in trials]))

    def get_state(self) -> dict[str, np.ndarray]:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        states = np.empty((len(self.datas), mujoco.mj_stateSize(self.model, spec)))
        for k, data in enumerate(self.datas):
            mujoco.mj_getState(self.model, data, states[k], spec)
        return {"physics": states, "commands": self.commands}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        for k, data in enumerate(self.datas):
            mujoco.mj_setState(self.model, data, state["physics"][k], spec)
            mujoco.mj_forward(self.model, data)
            self.qpos[k] = data.qpos
        self.commands = state["commands"].copy()


class LQRTrials:
    """K independent 1-D linear quadratic regulators (the paper's section 4.2)."""

    model = None
    control_period = 1.0
    joint_names = ["s"]

    def __init__(self, rngs: list[np.random.Generator]):
        from tasks import lqr

        self._lqr = lqr
        self.rngs = rngs
        self.state = np.zeros(len(rngs))
        self.commands = np.zeros((len(rngs), 1))
        self.t = 0

    def observe(self) -> np.ndarray:
        return self.state[:, None].copy()

    def step(self, u: np.ndarray) -> np.ndarray:
        noise = np.array([rng.normal(0.0, self._lqr.NOISE_STD) for rng in self.rngs])
        executed = np.clip(u[:, 0], -self._lqr.BOUND, self._lqr.BOUND)
        self.state, reward = self._lqr.step(self.state, u[:, 0], noise)
        self.commands = executed[:, None]
        self.t += 1
        return reward

    @property
    def sim_time(self) -> float:
        return float(self.t)

    def joint_angles(self) -> np.ndarray:
        return self.state[:, None]

    def body_poses(self, trials):
        return None, None

    def get_state(self) -> dict[str, np.ndarray]:
        return {"state": self.state, "commands": self.commands, "t": np.array(self.t)}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        self.state = state["state"].copy()
        self.commands = state["commands"].copy()
        self.t = int(state["t"])


def make_trials(task: str, rngs: list[np.random.Generator], task_kwargs: dict[str, Any]):
    if task == "crawler":
        return CrawlerTrials(rngs, **task_kwargs)
    if task == "lqr":
        return LQRTrials(rngs, **task_kwargs)
    raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")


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
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {', '.join(TASKS)}")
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
            self.greedy_steps = GREEDY_STEPS[self.task]
        if self.window == 0:
            self.window = max(1, self.steps // 100)
        self.workers = min(self.workers, self.trials)
        bad = [k for k in self.record_trials if not 0 <= k < self.trials]
        if bad:
            raise ValueError(f"record-trials {bad} outside 0..{self.trials - 1}")
        unknown = set(self.task_kwargs) - set(TASK_KEYS[self.task])
        if unknown:
            raise ValueError(f"unknown task key {sorted(unknown)[0]!r} for task {self.task!r}")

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


def trial_generators(seed: int, trials: list[int], n_trials: int) -> dict[str, list[np.random.Generator]]:
    """The learner, environment and evaluation generators of the given trials."""
    children = np.random.SeedSequence(seed).spawn(n_trials)
    streams = [children[k].spawn(3) for k in trials]
    return {name: [np.random.Generator(np.random.PCG64(s[i])) for s in streams]
            for i, name in enumerate(("learner", "env", "eval"))}


# ----------------------------------------------------------------------------- one chunk
def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _rng_states(rngs: dict[str, list[np.random.Generator]]) -> str:
    return json.dumps({name: [g.bit_generator.state for g in gens] for name, gens in rngs.items()})


def _set_rng_states(rngs: dict[str, list[np.random.Generator]], text: str) -> None:
    for name, states in json.loads(text).items():
        for g, state in zip(rngs[name], states):
            g.bit_generator.state = state


def _checkpoint_path(run_dir: Path, chunk: int) -> Path:
    return run_dir / "checkpoints" / f"chunk-{chunk}.npz"


def greedy_average_reward(config: RunConfig, trials: list[int], mean_params: np.ndarray,
                          rngs: list[np.random.Generator]) -> np.ndarray:
    """Mean reward per step of the mean controller ψ(s, w), no exploration, from the initial state."""
    if config.greedy_steps == 0:
        return np.full(len(trials), np.nan)
    controller = controllers_module.for_task(config.task)
    batch = make_trials(config.task, rngs, config.task_kwargs)
    total = np.zeros(len(trials))
    for _ in range(config.greedy_steps):
        s = controller.state_from_observation(batch.observe())
        total += batch.step(controller(s, mean_params))
    return total / config.greedy_steps


def run_chunk(config: RunConfig, chunk: int, run_dir: Path | None = None, resume: bool = False,
              progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Train the trials of ``config.chunks()[chunk]``; returns their curves and final numbers."""
    trials = config.chunks()[chunk]
    K = len(trials)
    rngs = trial_generators(config.seed, trials, config.trials)
    controller = controllers_module.for_task(config.task)
    learner = make_learner(config.agent, controller, rngs["learner"], task=config.task, **config.hparams)
    batch = make_trials(config.task, rngs["env"], config.task_kwargs)
    n_params = controller.n_params

    window_reward = np.zeros((K, config.n_windows))
    param_path = np.zeros((K, config.n_windows, n_params))
    scale_path = np.zeros((K, config.n_windows, learner.exploration_scale().shape[-1]))
    tail_start = config.steps - max(1, config.steps // 10)
    tail_reward = np.zeros(K)
    start = 0

    checkpoint = _checkpoint_path(run_dir, chunk) if run_dir is not None else None
    if resume and checkpoint is not None and checkpoint.exists():
        with np.load(checkpoint) as saved:
            start = int(saved["step"])
            window_reward, param_path, scale_path = saved["window_reward"], saved["param_path"], saved["scale_path"]
            tail_reward = saved["tail_reward"]
            learner.load_state_dict({k[len("learner/"):]: saved[k] for k in saved.files if k.startswith("learner/")})
            batch.set_state({k[len("trials/"):]: saved[k] for k in saved.files if k.startswith("trials/")})
            _set_rng_states(rngs, str(saved["rngs"]))

    recorder = None
    record_rows = [trials.index(k) for k in config.record_trials] if config.record and chunk == 0 else []
    if record_rows:
        from npgpe.recording import Recorder

        existing = sorted(run_dir.glob("run*.rrd"))
        path = run_dir / ("run.rrd" if start == 0 or not existing else f"run-{len(existing)}.rrd")
        recorder = Recorder(path, recording_id=f"npgpe-{config.task}-{config.agent}-seed{config.seed}",
                            model=batch.model, trials=list(config.record_trials), joint_names=batch.joint_names,
                            param_shape=(controller.n_controls, controller.n_state),
                            exploration_scale_of=learner.exploration_scale)

    diverged = False
    t = start
    reward_sum = 0.0
    try:
        for t in range(start, config.steps):
            s = controller.state_from_observation(batch.observe())
            u = learner.act(s)
            r = batch.step(u)
            learner.learn(r)
            w = t // config.window
            steps_in_window = t - w * config.window + 1
            window_reward[:, w] += r  # a sum until the window closes, then its mean
            if t >= tail_start:
                tail_reward += r
            if recorder is not None and t % config.record_every == 0:
                rows = record_rows
                xpos, xquat = batch.body_poses(rows)
                recorder.log_step(t, batch.sim_time, joint_angles=batch.joint_angles()[rows],
                                  commands=batch.commands[rows], reward=r[rows],
                                  average_reward=window_reward[rows, w] / steps_in_window,
                                  theta=learner.theta[rows], body_pos=xpos, body_quat=xquat)
            if (t + 1) % config.window == 0 or t + 1 == config.steps:
                window_reward[:, w] /= steps_in_window
                param_path[:, w] = learner.mean_params
                scale_path[:, w] = learner.exploration_scale()
            reward_sum += float(r.mean())
            if progress is not None and (t + 1) % 200 == 0:
                progress(200, reward_sum / 200)
                reward_sum = 0.0
            if checkpoint is not None and config.checkpoint_every and (t + 1) % config.checkpoint_every == 0 \
                    and t + 1 < config.steps:
                if recorder is not None:
                    recorder.flush()
                checkpoint.parent.mkdir(exist_ok=True)
                arrays = {"step": np.array(t + 1), "window_reward": window_reward, "param_path": param_path,
                          "scale_path": scale_path, "tail_reward": tail_reward, "rngs": np.array(_rng_states(rngs))}
                arrays.update({f"learner/{k}": v for k, v in learner.state_dict().items()})
                arrays.update({f"trials/{k}": v for k, v in batch.get_state().items()})
                _atomic_savez(checkpoint, arrays)
    except DivergedError:
        diverged = True
    finally:
        if recorder is not None:
            recorder.close()
    remainder = (t + 1 - start) % 200
    if progress is not None and remainder:
        progress(remainder, reward_sum / remainder)

    final_params = learner.mean_params
    if diverged:  # the numbers of a run that stopped early are not final: NaN, not a partial mean
        greedy = final_average = np.full(K, np.nan)
    else:
        greedy = greedy_average_reward(config, trials, final_params, rngs["eval"])
        final_average = tail_reward / (config.steps - tail_start)
    return {
        "trials": np.array(trials), "window_reward": window_reward, "param_path": param_path,
        "scale_path": scale_path, "final_average_reward": final_average,
        "final_mean_params": final_params, "greedy_average_reward": greedy, "diverged": diverged,
        "hparams": learner.hparams,
    }


# ----------------------------------------------------------------------------- all chunks
_PROGRESS = None


def _init_worker(counter):
    global _PROGRESS
    _PROGRESS = counter


def _worker(args):
    config, chunk, run_dir, resume = args
    chunk_trials = len(config.chunks()[chunk])

    def progress(n, mean_reward):  # counts trial-steps, summed over the workers
        with _PROGRESS.get_lock():
            _PROGRESS.value += n * chunk_trials

    return run_chunk(config, chunk, run_dir, resume, progress)


def run(config: RunConfig, run_dir: Path | None = None, resume: bool = False,
        progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Train every trial, split over ``config.workers`` processes; merge curves in trial order.

    ``progress(trial_steps, mean_reward)`` is called now and then with the trial-steps done since
    the last call (mean_reward is NaN when the workers report it).
    """
    started = time.perf_counter()
    n_chunks = len(config.chunks())
    if n_chunks == 1:
        parts = [run_chunk(config, 0, run_dir, resume,
                           None if progress is None else lambda n, reward: progress(n * config.trials, reward))]
    else:
        counter = multiprocessing.get_context("fork").Value("q", 0)
        with multiprocessing.get_context("fork").Pool(n_chunks, _init_worker, (counter,)) as pool:
            pending = pool.map_async(_worker, [(config, c, run_dir, resume) for c in range(n_chunks)])
            seen = 0
            while not pending.ready():
                pending.wait(0.2)
                if progress is not None and counter.value > seen:
                    progress(counter.value - seen, float("nan"))
                    seen = counter.value
            parts = pending.get()
    wall = time.perf_counter() - started

    order = np.argsort(np.concatenate([p["trials"] for p in parts]))
    merged = {key: np.concatenate([p[key] for p in parts])[order]
              for key in ("window_reward", "param_path", "scale_path", "final_average_reward",
                          "final_mean_params", "greedy_average_reward")}
    merged["diverged"] = any(p["diverged"] for p in parts)
    merged["hparams"] = parts[0]["hparams"]
    merged["wall_seconds"] = wall
    merged["steps_axis"] = np.minimum(np.arange(1, config.n_windows + 1) * config.window, config.steps)
    return merged
