"""``train``: what ``npgpe train`` does, a config in, a run directory and its result out.

Bad input raises ValueError with a one-line message before anything in the directory is touched
(a checkpoint that cannot be used: ``CheckpointError``, a ValueError); a failed write raises
``OSError`` naming the file, every file written before it intact; a stop signal raises
``Interrupted`` after checkpointing.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

import tasks
from npgpe.training import rundir
from npgpe.training.checkpoints import checkpoint_path, extension_problem, read_checkpoint
from npgpe.training import feasibility
from npgpe.training.config import RESUMABLE_KEYS, Plan, RunConfig, as_config, current_keys, default_hparams
from npgpe.training.pool import train_all
from npgpe.training import writer_lock
from npgpe.algorithms.registry import ran_with as ran_with_hparams
from npgpe.training.rundir import writing


def validate(config: RunConfig) -> Plan:
    """The plan of ``config``, with the learner and the task built once, so that every bad value is
    reported before any I/O."""
    plan = Plan.resolve(config)
    rng = [np.random.default_rng(0)]
    plan.make_learner(rng)
    plan.make_trials(rng)
    return plan


def resolved_config(config: dict[str, Any]) -> dict[str, Any]:
    """A config dict with its hyper-parameters and task options completed by their defaults, so that
    giving a default explicitly is no change."""
    resolved = dict(config)
    with contextlib.suppress(KeyError, TypeError, ValueError):
        resolved["hparams"] = {**default_hparams(config["learner"], config["task"]), **config["hparams"]}
    with contextlib.suppress(KeyError, TypeError, ValueError):
        resolved["task_kwargs"] = tasks.get(config["task"]).resolve_options(config["task_kwargs"])
    return resolved


def _config_differences(stored: dict[str, Any], given: dict[str, Any], ran_with: dict[str, Any] | None = None
                        ) -> list[str]:
    """'key (stored a, given b)' for each key that may not change on resume; hparams and task options
    one entry per key (``hparams.alpha``), completed by their defaults when task and learner are the same:
    the stored ones by what the run ran with (``ran_with``, rundir.stored_ran_with) where that is known, so
    that a default changed since shows as a difference, not as the stored value."""
    if (stored.get("learner"), stored.get("task")) == (given.get("learner"), given.get("task")):
        stored, given = resolved_config(stored), resolved_config(given)  # else their defaults differ anyway
        for key in ("hparams", "task_kwargs"):
            if ran_with and isinstance(ran_with.get(key), dict):
                stored[key] = (ran_with_hparams(given["learner"], ran_with[key]) if key == "hparams"
                               else dict(ran_with[key]))
    differ = []
    for key in sorted(set(stored) | set(given)):
        a, b = stored.get(key), given.get(key)
        if key in RESUMABLE_KEYS or a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            differ += [f"{key}.{k} (stored {a.get(k)!r}, given {b.get(k)!r})"
                       for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        else:
            differ.append(f"{key} (stored {a!r}, given {b!r})")
    return differ


def _ran_with(plan: Plan) -> dict[str, Any]:
    """The run's hyper-parameters and task options as completed today (config.json's ``ran_with``)."""
    return json.loads(json.dumps({"hparams": plan.hparams.to_dict(), "task_kwargs": plan.task_options}))


def _check_resume(out: Path, config: RunConfig) -> dict[str, Any]:
    """The keys that cannot change on resume must equal the stored ones and the steps may only grow;
    the stored config."""
    stored = rundir.stored_config(out)
    differ = _config_differences(stored, config.to_json(), rundir.stored_ran_with(out))
    if config.steps == stored.get("steps") and config.window != stored.get("window"):
        differ.append(f"window (stored {stored.get('window')!r}, given {config.window!r})")
    if differ:
        raise ValueError(f"--resume: the arguments differ from the stored run in {'; '.join(differ)} (a default "
                         f"changed since the run began is a difference: give the stored value with --set)")
    if config.steps < stored["steps"]:
        raise ValueError(f"--resume: --steps {config.steps} is smaller than the stored run's {stored['steps']}: "
                         f"a run can be extended, not shortened")
    return stored


def _check_continuation(out: Path, config: RunConfig, stored: dict[str, Any]) -> None:
    """The checkpoints split the trials over the workers as ``config`` does, and each can be continued
    to ``config.steps`` exactly (``runner.extension_problem``)."""
    try:
        stored_split = RunConfig(**stored).chunks()
    except (TypeError, ValueError) as error:
        raise ValueError(f"--resume: the config in {out / 'config.json'} is not valid: {error}") from None
    if stored_split != config.chunks():
        raise ValueError(f"--resume: the checkpoints hold the trials per worker as {stored_split}, these arguments "
                         f"split them as {config.chunks()}; resume with --workers {stored['workers']} and the stored "
                         f"--record/--record-trials")
    for chunk in range(len(config.chunks())):
        path = checkpoint_path(out, chunk)
        if path.exists():
            arrays = read_checkpoint(path)
            problem = extension_problem(current_keys(json.loads(str(arrays["config"]))), int(arrays["step"]), config)
            if problem is not None:
                raise ValueError(f"--resume: {problem}")



def train(config: RunConfig | dict[str, Any], out: str | os.PathLike | None = None, *, resume: bool = False,
          force: bool = False, progress: Callable[[int, float], None] | None = None,
          allow_infeasible: bool = False) -> dict[str, Any]:
    """Train ``config`` (a RunConfig or its dict); write the run directory ``out`` when given.

    Returns the result (the contents of result.json) with the curves under ``"curves"``.
    ``resume`` continues the run in ``out`` from its checkpoints: the config must match the stored one
    but for ``RESUMABLE_KEYS``, and a larger ``steps`` extends the run to the result of a run started
    with it (``runner.extension_problem`` says what is refused); ``force`` overwrites an existing run
    directory (its previous run's files stay until the new run has written its config). While it writes
    ``out``, no other process can (``writer_lock``: a second writer gets ``DirectoryBusy``, a
    ValueError naming the holder). ``progress(trial_steps, mean_reward)``
    is called now and then. A learner whose predicted time or memory makes the budget infeasible
    (``npgpe.training.feasibility``) is refused with a ValueError naming the prediction, unless
    ``allow_infeasible``.
    """
    config = as_config(config)
    plan = validate(config)
    if not allow_infeasible:
        feasibility.check(plan)
    out = None if out is None else Path(out)
    if config.record and out is None:
        raise ValueError("record needs a run directory (out) to write run.rrd in")
    if resume and out is None:
        raise ValueError("--resume needs --out DIR of the run to continue")
    if out is None:
        return _train_into(plan, None, resume=False, force=False, progress=progress)
    if resume:
        if not out.is_dir():
            rundir.stored_config(out)  # raises, naming the missing config.json
    else:
        rundir.check_run_dir(out, force)  # before anything is made; again under the lock
        rundir.make_run_dir(out)
    with writer_lock.held(out):
        return _train_into(plan, out, resume=resume, force=force, progress=progress)


def _train_into(plan: Plan, out: Path | None, *, resume: bool, force: bool, progress) -> dict[str, Any]:
    """``train`` once its run directory is held: the checks that read it, the run, its outputs."""
    config = plan.config
    if out is not None:
        rundir.refuse_links(out)
    if resume:
        stored = _check_resume(out, config)
        finished = rundir.finished_result(out, config.steps)
        if finished is not None:
            finished["already_finished"] = True
            return finished
        _check_continuation(out, config, stored)
        if not any(checkpoint_path(out, chunk).exists() for chunk in range(len(config.chunks()))):
            raise ValueError(f"--resume: {out} has no checkpoint to continue from")
    elif out is not None:
        rundir.check_run_dir(out, force)
        with rundir.replacing(out) if force else contextlib.nullcontext():
            rundir.write_config(out, config.to_json(), _ran_with(plan))

    result = train_all(plan, out, resume=resume, progress=progress)
    payload = _payload(plan, result, resume)
    if out is not None:
        _write_outputs(out, config, result, payload)
        if resume and stored != config.to_json():  # extended, or run with other resumable settings
            rundir.write_config(out, config.to_json(), _ran_with(plan))
    payload["curves"] = {"steps": result["steps_axis"], "window_reward": result["window_reward"],
                         "param_path": result["param_path"], "scale_path": result["scale_path"]}
    return payload



def _payload(plan: Plan, result: dict[str, Any], resume: bool) -> dict[str, Any]:
    config, spec = plan.config, plan.spec
    greedy = float(np.mean(result["greedy_average_reward"]))
    trial_steps = result["trial_steps_trained"]  # the agent steps of all trials this process took
    payload = {
        "task": config.task, "learner": config.learner, "steps": config.steps, "trials": config.trials,
        "seed": config.seed, "hparams": result["hparams"], "task_options": dict(plan.task_options),
        "final_average_reward": float(np.mean(result["final_average_reward"])),
        "final_average_reward_per_trial": result["final_average_reward"].tolist(),
        "greedy_average_reward": greedy,
        "greedy_average_reward_per_trial": result["greedy_average_reward"].tolist(),
        "greedy_steps": config.greedy_steps,
        "reward_unit": spec.reward_unit,
        "final_mean_params": result["final_mean_params"].tolist(),
        "wall_seconds": result["wall_seconds"],
        "train_seconds": result["train_seconds"],
        # training only, the steps this process trained (a resume continues from its checkpoint): the
        # greedy evaluation's time and steps are left out; 0 when there was nothing left to train
        "trial_steps_per_second": (trial_steps / result["train_seconds"]) if result["train_seconds"] > 0 else 0.0,
        # the compute axis (learner and physics: the CPU seconds of the training processes, all their
        # threads; a pause or a busy core does not count): CPU seconds per agent step of one trial, over
        # the steps this process took (a resume or an early stop counts what it ran)
        "train_cpu_seconds": result["train_cpu_seconds"],
        "cpu_seconds_per_trial_step": result["train_cpu_seconds"] / trial_steps if trial_steps else None,
        "diverged": result["diverged"],
        "invalid_physics": result["invalid_physics"],
        # the trials that stopped, each alone; the others' numbers are theirs (training.loop.train_chunk_alone)
        "stopped_trials": result["stopped_trials"],
        "versions": rundir.versions(),
    }
    if result["stop_reason"]:
        payload["stop_reason"] = result["stop_reason"]
    period = payload["task_options"].get("control_period", spec.control_period)  # a task option, where it is one
    if period is not None:
        payload["greedy_forward_speed"] = greedy / period
    payload.update({f"reference_{k}": v for k, v in spec.reference.items()})
    if resume:
        payload["resumed"] = True
    return payload


def _write_outputs(out: Path, config: RunConfig, result: dict[str, Any], payload: dict[str, Any]) -> None:
    from npgpe.training.plots import plot_learning_curve

    rundir.write_curves(out, {"steps": result["steps_axis"], "window_reward": result["window_reward"],
                              "param_path": result["param_path"], "scale_path": result["scale_path"],
                              "final_average_reward": result["final_average_reward"],
                              "final_mean_params": result["final_mean_params"],
                              "greedy_average_reward": result["greedy_average_reward"],
                              **{k: result[k] for k in ("state_mean", "state_std") if k in result}})
    with writing(out / rundir.PLOT):
        plot_learning_curve(out / rundir.PLOT, config, result)
    rundir.write_json(out / rundir.RESULT, payload)

