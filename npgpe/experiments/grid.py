"""A sweep's cells: the grid spec (flags or TOML) expanded into configs, and each cell's identity.

``Spec`` is a grid (and random samples) over learners × hyper-parameters or task options × tasks ×
seeds; ``cells()`` expands it into RunConfigs. A cell is known by the SHA-256 of its config
completed by the defaults (``cell_id``), so a sweep started again reruns only the cells without a result.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

import tasks as task_registry
from npgpe.training.config import RunConfig

SAMPLERS = ("uniform", "loguniform")


# ----------------------------------------------------------------------------- the spec
def parse_value(text: str, what: str) -> Any:
    """A number, a JSON value (true, "text", [1, 2]) or else the text itself; non-finite numbers refused."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        try:
            value = float(text)  # also takes inf and nan, to reject them below
        except ValueError:
            value = text
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {text!r}")
    return value


def parse_seeds(text: str) -> list[int]:
    """'0-11', '3', '0,4,7' or '0-3,10-11' as a list of distinct non-negative integers."""
    seeds = []
    for part in str(text).split(","):
        low, dash, high = part.strip().partition("-")
        try:
            values = range(int(low), int(high) + 1) if dash else [int(low)]
        except ValueError:
            raise ValueError(f"--seeds expects integers and ranges such as 0-11 or 0,4,7, got {text!r}") from None
        if dash and int(high) < int(low) or min(values, default=0) < 0:
            raise ValueError(f"--seeds expects non-negative ascending ranges such as 0-11, got {text!r}")
        seeds += values
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds lists no seed or a seed twice: {text!r}")
    return seeds


def _key_value(text: str, flag: str) -> tuple[str, str]:
    key, sep, raw = text.partition("=")
    if not sep or not key.strip() or not raw.strip():
        raise ValueError(f"{flag} expects KEY=VALUE, got {text!r}")
    return key.strip(), raw.strip()


def parse_names(value: str | Iterable[str], flag: str, known: list[str]) -> list[str]:
    """A comma-separated list (or an iterable) of distinct names, each one of ``known``."""
    names = [n.strip() for n in value.split(",")] if isinstance(value, str) else [str(n) for n in value]
    if not names or not all(names):
        raise ValueError(f"{flag} expects comma-separated names, got {value!r}")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"{flag}: unknown {', '.join(map(repr, unknown))} (choose from {', '.join(known)})")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} names one twice: {value!r}")
    return names


@dataclass
class Spec:
    """The cells of a sweep: every task × learner × hyper-parameter point × seed.

    The points are the Cartesian product of ``grid`` (key → values), each combined with ``samples``
    random draws of the ``sample`` keys (key → (sampler, low, high)) from one generator seeded by
    ``sample_seed``, drawn once and shared by every task, learner and grid value, so that every learner
    is tried at the same points (the same budget). ``fixed`` keys hold one value in every cell. A key
    is a learner hyper-parameter or a task option (``npgpe list``), as with ``npgpe train --set``.
    """

    tasks: list[str]
    learners: list[str]
    seeds: list[int]
    steps: int
    trials: int = 1
    grid: dict[str, list[Any]] = field(default_factory=dict)
    fixed: dict[str, Any] = field(default_factory=dict)
    sample: dict[str, tuple[str, float, float]] = field(default_factory=dict)
    samples: int = 0
    sample_seed: int = 0
    greedy_steps: int = -1
    window: int = 0

    def __post_init__(self):
        from npgpe.algorithms import learner_names

        self.tasks = parse_names(self.tasks, "--task", task_registry.names())
        self.learners = parse_names(self.learners, "--learner", learner_names())
        for name in ("steps", "trials", "samples", "sample_seed", "window", "greedy_steps"):
            value = getattr(self, name)
            low = {"steps": 1, "trials": 1, "greedy_steps": -1}.get(name, 0)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer ≥ {low}, got {value!r}")
        for key, values in self.grid.items():
            if not isinstance(values, list) or not values:
                raise ValueError(f"--grid {key} needs a list of one or more values, got {values!r}")
            if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
                raise ValueError(f"--grid {key} lists a value twice: {values!r}")
        for key, (sampler, low, high) in self.sample.items():
            if sampler not in SAMPLERS or not (isinstance(low, (int, float)) and isinstance(high, (int, float))):
                raise ValueError(f"--sample {key}: expected {'|'.join(SAMPLERS)}:LOW:HIGH, got {sampler}:{low}:{high}")
            if not (math.isfinite(low) and math.isfinite(high) and low < high) or sampler == "loguniform" and low <= 0:
                raise ValueError(f"--sample {key}: needs finite LOW < HIGH (LOW > 0 for loguniform), got {low}:{high}")
        if bool(self.sample) != bool(self.samples):
            raise ValueError("--sample KEY=... and --samples N go together" if self.sample
                             else "--samples N needs --sample KEY=SAMPLER:LOW:HIGH")
        twice = sorted((set(self.grid) & set(self.fixed)) | (set(self.grid) & set(self.sample))
                       | (set(self.fixed) & set(self.sample)))
        if twice:
            raise ValueError(f"{', '.join(twice)} given by more than one of --grid, --set and --sample")
        self.seeds = parse_seeds(",".join(map(str, self.seeds))) if not isinstance(self.seeds, str) \
            else parse_seeds(self.seeds)

    @classmethod
    def from_flags(cls, *, tasks: str, learners: str, seeds: str, steps: int, grid: Iterable[str] = (),
                   fixed: Iterable[str] = (), sample: Iterable[str] = (), **rest) -> "Spec":
        """The spec from the command line's strings: ``grid`` items 'KEY=V1,V2', ``fixed`` 'KEY=VALUE',
        ``sample`` 'KEY=SAMPLER:LOW:HIGH'."""
        grid_values = {}
        for item in grid:
            key, raw = _key_value(item, "--grid")
            if key in grid_values:
                raise ValueError(f"--grid {key} given twice")
            grid_values[key] = [parse_value(v.strip(), f"--grid {key}") for v in raw.split(",")]
        fixed_values = {}
        for item in fixed:
            key, raw = _key_value(item, "--set")
            fixed_values[key] = parse_value(raw, key)
        samplers = {}
        for item in sample:
            key, raw = _key_value(item, "--sample")
            parts = raw.split(":")
            try:
                samplers[key] = (parts[0], float(parts[1]), float(parts[2]))
                if len(parts) != 3:
                    raise ValueError
            except (IndexError, ValueError):
                raise ValueError(f"--sample expects KEY={'|'.join(SAMPLERS)}:LOW:HIGH, got {item!r}") from None
        return cls(tasks=tasks, learners=learners, seeds=seeds, steps=steps, grid=grid_values, fixed=fixed_values,
                   sample=samplers, **rest)

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> "Spec":
        """The spec from a TOML file whose keys are the flags' names::

            task = "crawler"            # or a list: ["crawler", "lqr"]
            learner = ["npg-w", "npg-u"]  # "agent", its old name, is read too
            seeds = "0-11"              # or a list of integers
            steps = 20000
            trials = 1                  # and samples, sample_seed, greedy_steps, window
            [grid]
            alpha = [0.1, 0.316, 1.0]
            [set]
            baseline = "optimal"
            [sample]
            init_std = "loguniform:0.1:2"
        """
        path = Path(path)
        try:
            table = tomllib.loads(path.read_text())
            if "agent" in table and "learner" not in table:
                table["learner"] = table.pop("agent")
        except OSError as error:
            raise ValueError(f"--config {path}: {error.strerror or error}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
            raise ValueError(f"--config {path} is not valid TOML: {str(error).splitlines()[0]}") from None
        known = {"task", "learner", "seeds", "steps", "trials", "grid", "set", "sample", "samples", "sample_seed",
                 "greedy_steps", "window"}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"--config {path}: unknown key {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        missing = [k for k in ("task", "learner", "seeds", "steps") if k not in table]
        if missing:
            raise ValueError(f"--config {path} lacks {', '.join(missing)}")
        for name in ("grid", "set", "sample"):
            if not isinstance(table.get(name, {}), dict):
                raise ValueError(f"--config {path}: {name} must be a table ([{name}])")
        grid = {k: v if isinstance(v, list) else [v] for k, v in table.get("grid", {}).items()}
        try:
            return cls.from_flags(
                tasks=table["task"], learners=table["learner"],
                seeds=table["seeds"] if isinstance(table["seeds"], str) else ",".join(map(str, table["seeds"])),
                steps=table["steps"], fixed=[], sample=[f"{k}={v}" for k, v in table.get("sample", {}).items()],
                **{k: table[k] for k in ("trials", "samples", "sample_seed", "greedy_steps", "window") if k in table},
            )._with(grid=grid, fixed=dict(table.get("set", {})))
        except ValueError as error:
            raise ValueError(f"--config {path}: {error}") from None

    def _with(self, **changes) -> "Spec":
        fields = {**self.__dict__, **changes}
        return Spec(**fields)

    def points(self) -> list[dict[str, Any]]:
        """The hyper-parameter points (key → value), grid order, then the sample index."""
        keys = list(self.grid)
        combos = [dict(zip(keys, values)) for values in itertools.product(*(self.grid[k] for k in keys))]
        if not self.samples:
            return combos
        rng = np.random.default_rng(self.sample_seed)
        draws = []
        for _ in range(self.samples):
            draw = {}
            for key in sorted(self.sample):
                sampler, low, high = self.sample[key]
                u = rng.uniform()
                draw[key] = float(low + (high - low) * u) if sampler == "uniform" else \
                    float(math.exp(math.log(low) + (math.log(high) - math.log(low)) * u))
            draws.append(draw)
        return [{**combo, **draw} for combo in combos for draw in draws]

    def swept_keys(self) -> list[str]:
        return [*self.grid, *sorted(self.sample)]

    def cells(self) -> list[RunConfig]:
        """Every cell's config: task × learner × point × seed, in that nesting order."""
        configs = []
        for task, learner, point in itertools.product(self.tasks, self.learners, self.points()):
            options = task_registry.get(task).options
            hparams, task_kwargs = {}, {}
            for key, value in {**self.fixed, **point}.items():
                (task_kwargs if key in options else hparams)[key] = value
            for seed in self.seeds:
                configs.append(make_config(task=task, learner=learner, steps=self.steps, trials=self.trials, seed=seed,
                                           hparams=hparams, task_kwargs=task_kwargs,
                                           greedy_steps=self.greedy_steps, window=self.window))
        return configs

    def to_json(self) -> dict[str, Any]:
        return {**self.__dict__, "sample": {k: list(v) for k, v in self.sample.items()}}


def make_config(**fields) -> RunConfig:
    """A cell's RunConfig: one process (a cell is one Ray task with one CPU), no recording; ValueError
    naming the problem."""
    try:
        return RunConfig(**{"workers": 1, **fields})
    except TypeError as error:
        raise ValueError(f"bad config: {error}") from None


# ----------------------------------------------------------------------------- cells
def canonical(config: RunConfig) -> dict[str, Any]:
    """The config completed by its defaults (hyper-parameters and task options), ``workers`` left out:
    the numbers depend on nothing else (the same seed gives the same bytes for any worker count)."""
    from npgpe.algorithms.registry import identity_hparams
    from npgpe.training.api import resolved_config

    resolved = resolved_config(config.to_json())
    resolved.pop("workers")
    resolved["hparams"] = identity_hparams(config.learner, resolved["hparams"])  # neutral options at defaults out
    return resolved


def cell_id(config: RunConfig) -> str:
    """SHA-256 of the canonical config as sorted JSON: equal configs, equal ids, whoever runs them. The
    hashed form keeps the key names the ids were first computed with (``agent`` for the learner), so
    that the cells of sweeps and benches written before a rename are found again."""
    form = canonical(config)
    form["agent"] = form.pop("learner")
    return hashlib.sha256(json.dumps(form, sort_keys=True).encode()).hexdigest()


def cell_name(config: RunConfig) -> str:
    return f"{config.task}-{config.learner}-seed{config.seed}-{cell_id(config)[:12]}"
