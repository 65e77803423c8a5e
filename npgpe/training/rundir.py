"""Run directories: their layout, atomic writes, and reading a finished run back.

A run directory holds ``config.json`` (everything needed to rerun it), ``result.json``,
``curves.npz``, ``learning_curve.png``, ``run*.rrd`` when recording, and ``checkpoints/``.
Every file is written whole or not at all (a temporary file, then ``os.replace``); a failed
write is an ``OSError`` naming the file, and every file written before it stays intact. One process
writes a run directory at a time (``writer_lock``), and ``--force`` keeps the previous run until the
new one has written its first file (``replacing``).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from npgpe import _kernels
from npgpe.training.config import RunConfig, as_config, controller_for, current_keys
from npgpe.training.normaliser import apply as apply_normaliser
from npgpe.training.writer_lock import LOCK_FILE

CONFIG, RESULT, CURVES, PLOT, CHECKPOINTS = "config.json", "result.json", "curves.npz", "learning_curve.png", \
    "checkpoints"
STASH = ".replaced"  # the previous run's files while ``--force`` starts a new one


@contextlib.contextmanager
def writing(path: Path):
    """Re-raise an OSError as one naming ``path``, the file being written: a full disk inside ``np.savez``
    names no file, and a failed temporary file or directory is reported as the file it was for."""
    try:
        yield
    except OSError as error:
        raise OSError(error.errno, error.strerror or str(error), str(path)) from None


def new_file(path: Path, mode: str = "wb"):
    """``path`` opened as a new file, never through a link: whatever is at ``path`` (a stale temporary
    file, or a symbolic link planted there) is removed first, and the file is created exclusively
    (``O_EXCL | O_NOFOLLOW``), so nothing outside the directory is ever written through it."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    return os.fdopen(fd, mode)


def atomic_write_text(path: Path, text: str) -> None:
    """``path`` replaced by ``text`` whole or not at all (a new temporary file beside it, then ``os.replace``)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with writing(path):
            with new_file(tmp, "w") as f:
                f.write(text)
            os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


def atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with writing(path), new_file(tmp) as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise



def versions() -> dict[str, str]:
    found = {}
    for name in ("mujoco", "dm_control", "rerun-sdk", "numpy", "npgpe"):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "unknown"
    found["kernels"] = _kernels.state()  # "avx2": numbers reproducible bit for bit on any x86-64 CPU with AVX2
    return found



def check_run_dir(out: Path, force: bool) -> None:
    """``out`` can take a new run: absent, empty, or ``force`` (ValueError naming the problem; reads only)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if out.is_dir() and not force and any(p.name not in (LOCK_FILE, STASH) for p in out.iterdir()):
        raise ValueError(f"run directory {out} exists; pass --force to overwrite or --resume to continue")


def refuse_links(out: Path) -> None:
    """ValueError when a folder the run writes into (``checkpoints/``, the ``--force`` stash) is a
    symbolic link: a link planted there would send the run's files outside its directory."""
    for name in (CHECKPOINTS, STASH):
        if (out / name).is_symlink():
            raise ValueError(f"{out / name} is a symbolic link: a run directory's folders must be its own "
                             f"(remove it)")


def make_run_dir(out: Path) -> None:
    """``out`` exists and can be written (ValueError naming the problem otherwise)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        new_file(probe).close()
        probe.unlink()
    except OSError as error:
        raise ValueError(f"cannot write to --out {out}: {error.strerror or error}") from None


def _run_files(out: Path) -> list[Path]:
    """The files and folders of the run in ``out`` (others a user put there are not the run's)."""
    return [p for p in [out / name for name in (CONFIG, RESULT, CURVES, PLOT, CHECKPOINTS)] + sorted(out.glob("run*.rrd"))
            if p.exists()]


@contextlib.contextmanager
def replacing(out: Path):
    """``--force``: the previous run's files moved aside (``out/.replaced/``) while the new run writes its
    first file inside; put back if that fails, deleted once it succeeded. A replacement cut short (kill -9)
    is finished on the next: the old files come back unless the new run's config.json was written."""
    stash = out / STASH
    if stash.exists():
        _settle(out, stash)
    old = _run_files(out)
    if not old:
        yield
        return
    stash.mkdir()
    for path in old:
        os.replace(path, stash / path.name)
    try:
        yield
    except BaseException:
        _put_back(out, stash)
        raise
    shutil.rmtree(stash, ignore_errors=True)


def _put_back(out: Path, stash: Path) -> None:
    for path in stash.iterdir():
        os.replace(path, out / path.name)
    stash.rmdir()


def _settle(out: Path, stash: Path) -> None:
    if (out / CONFIG).exists():
        shutil.rmtree(stash, ignore_errors=True)
    else:
        _put_back(out, stash)


RUN_FILE_NAMES = re.compile(r"(config\.json|result\.json|curves\.npz|learning_curve\.png|checkpoints/chunk-\d+\.npz"
                            r"|run(-\d+)?\.rrd)")
_MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".rrd": b"RRF2"}
PER_TRIAL = ("window_reward", "param_path", "scale_path", "final_average_reward", "final_mean_params",
             "greedy_average_reward", "state_mean", "state_std")


def run_files_of(run_dir: Path) -> dict[str, bytes]:
    """Each file of the run in ``run_dir`` (the layout's names; not its lock) by its path in it, as bytes."""
    return {name: (run_dir / name).read_bytes() for name in
            sorted(p.relative_to(run_dir).as_posix() for p in run_dir.rglob("*") if p.is_file())
            if RUN_FILE_NAMES.fullmatch(name)}


def check_run_files(files: dict[str, bytes], config: RunConfig) -> None:
    """The files of a run directory that arrive from elsewhere (a sweep's cell, sent back by a Ray worker)
    are those ``train`` writes for ``config`` and nothing else: the names of the layout, JSON objects,
    arrays only (no pickles) with one row per trial, config.json holding ``config``. ValueError naming the
    first file that is not."""
    import io

    for name, content in files.items():
        if not isinstance(name, str) or not RUN_FILE_NAMES.fullmatch(name) or not isinstance(content, bytes):
            raise ValueError(f"{name!r} is not a file of a run directory")
        suffix = Path(name).suffix
        if suffix in _MAGIC and not content.startswith(_MAGIC[suffix]):
            raise ValueError(f"{name} is not a {suffix[1:]} file")
        if suffix == ".json":
            try:
                payload = json.loads(content)
            except ValueError as error:
                raise ValueError(f"{name} is not JSON ({error})") from None
            if not isinstance(payload, dict):
                raise ValueError(f"{name} is not a JSON object")
            if name == CONFIG and current_keys(payload.get("config") or {}) != config.to_json():
                raise ValueError(f"{name} holds another run's config")
        if suffix == ".npz":
            try:
                with np.load(io.BytesIO(content), allow_pickle=False) as saved:
                    arrays = {key: saved[key] for key in saved.files}
            except Exception as error:  # noqa: BLE001 - a damaged or pickled archive raises many kinds
                raise ValueError(f"{name} is not an archive of plain arrays ({type(error).__name__})") from None
            wrong = [key for key, a in arrays.items() if a.dtype.kind not in "biufcU"
                     or name == CURVES and key in PER_TRIAL and (a.ndim == 0 or len(a) != config.trials)]
            if wrong:
                raise ValueError(f"{name}: array {wrong[0]} has dtype {arrays[wrong[0]].dtype} and shape "
                                 f"{arrays[wrong[0]].shape}, not one row per trial of {config.trials} of numbers")
    if CONFIG not in files or RESULT not in files:
        raise ValueError("the run's config.json or result.json is missing")


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write atomically: a crash or a full disk leaves the previous file, never half of one."""
    atomic_write_text(path, json.dumps(payload, indent=2, allow_nan=True) + "\n")



def stored_config(out: Path) -> dict[str, Any]:
    path = out / CONFIG
    try:
        stored = current_keys(json.loads(path.read_text())["config"])
        as_config(stored)  # every key there, of its type and range
    except RecursionError:
        raise ValueError(f"--resume: cannot read {path}: its JSON nests too deep") from None
    except (OSError, KeyError, TypeError, ValueError, AttributeError) as error:
        raise ValueError(f"--resume: cannot read {path}: {error}") from None
    return stored



def finished_result(out: Path, steps: int) -> dict[str, Any] | None:
    """result.json of a run that finished ``steps`` steps without stopping early, else None."""
    path = out / RESULT
    if not path.exists():
        return None
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    finished = result.get("steps") == steps and not result.get("diverged") and not result.get("invalid_physics")
    return result if finished else None



def write_curves(out: Path, arrays: dict[str, np.ndarray]) -> None:
    """curves.npz of the run in ``out``, atomically."""
    atomic_savez(Path(out) / CURVES, arrays)


def write_config(out: Path, config: dict[str, Any], ran_with: dict[str, Any] | None = None) -> None:
    """config.json: the run's config, the versions it ran with and, as ``ran_with``, its hyper-parameters
    and task options completed by the defaults of the day ({"hparams", "task_kwargs"}), so that a resume
    under later defaults knows what the run ran with."""
    payload = {"config": config, "versions": versions()}
    if ran_with is not None:
        payload["ran_with"] = ran_with
    write_json(Path(out) / CONFIG, payload)


def stored_ran_with(out: Path) -> dict[str, Any] | None:
    """The stored run's completed hyper-parameters and task options ({"hparams", "task_kwargs"}, either may be
    absent): config.json's ``ran_with``, or for a run written before it, the hyper-parameters of its
    result.json; None when neither is there."""
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        ran = json.loads((Path(out) / CONFIG).read_text())["ran_with"]
        if isinstance(ran, dict):
            return ran
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        hparams = json.loads((Path(out) / RESULT).read_text())["hparams"]
        if isinstance(hparams, dict):
            return {"hparams": hparams}
    return None


@dataclass
class Run:
    """A finished run read back from its directory."""

    path: Path
    config: RunConfig
    result: dict[str, Any]
    curves: dict[str, np.ndarray]

    @property
    def final_mean_params(self) -> np.ndarray:
        """w of every trial at the end of training, (K, n)."""
        return np.asarray(self.result["final_mean_params"], dtype=float)

    @property
    def normaliser(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The frozen state normaliser (μ, σ) (K, n_state) of a run that normalised its states, else None."""
        if "state_mean" not in self.curves:
            return None
        return self.curves["state_mean"], self.curves["state_std"]

    def policy(self, observation, trial: int = 0) -> np.ndarray:
        """The greedy action ψ(s, w) of trial ``trial`` for one observation (an array or a dm_env dict),
        on the state normalised as at the end of training where the run normalised it."""
        if not 0 <= trial < len(self.final_mean_params):
            raise ValueError(f"trial {trial} outside 0..{len(self.final_mean_params) - 1}")
        controller = controller_for(self.config.task)
        s = controller.state_from_observation(observation)
        if self.normaliser is not None:
            s = apply_normaliser(s, self.normaliser[0][trial], self.normaliser[1][trial])
        return controller(s[None], self.final_mean_params[trial][None])[0]


def load_run(path: str | os.PathLike) -> Run:
    """The run in directory ``path`` (config.json, result.json, curves.npz); ValueError naming what is missing."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"run directory {path} does not exist")
    try:
        config = as_config(json.loads((path / CONFIG).read_text())["config"])
        result = json.loads((path / RESULT).read_text())
        with np.load(path / CURVES, allow_pickle=False) as saved:
            curves = {k: saved[k] for k in saved.files}
    except (OSError, KeyError, TypeError, ValueError, AttributeError, MemoryError) as error:
        raise ValueError(f"cannot read the run in {path}: {error}") from None
    except RecursionError:
        raise ValueError(f"cannot read the run in {path}: its JSON nests too deep") from None
    if not np.all(np.isfinite(np.asarray(result.get("final_mean_params", [np.nan]), dtype=float))):
        raise ValueError(f"the run in {path} has no finite final parameters (it stopped early)")
    return Run(path, config, result, curves)

