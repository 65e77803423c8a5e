"""What every learner shares: typed hyper-parameters, the Learner protocol and the K-trial base class.

A learner holds K independent trials in one object: θ (K, d), one numpy Generator per trial, and
steps all K in one numpy call. Parameter-based learners step by ``ask() -> w̃`` / ``tell(r)`` and
never evaluate the controller ψ; step-based ones by ``act(s) -> u`` / ``learn(r)``. Sums run in a
fixed order (``ordered_dot``) so that K batched trials equal K single ones bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from npgpe.algorithms.distributions import upper_indices


class DivergedError(FloatingPointError):
    """θ of some trial became non-finite; ``trial``: that trial's index among the learner's (None: unknown)."""

    def __init__(self, message: str, trial: int | None = None):
        super().__init__(message)
        self.trial = trial

    def __reduce__(self):  # crosses from a worker process with its trial
        return type(self), (str(self), self.trial)

    def naming(self, trial: int) -> str:
        """The message with the run's trial number ``trial`` where it names the learner's row."""
        return str(self).replace(f" of trial {self.trial} ", f" of trial {trial} ", 1)


def number(default, low=-math.inf, high=math.inf, low_open=False, high_open=False, integer=False, doc="",
           neutral=False):
    """A numeric hyper-parameter field with its admissible range (checked by :class:`Hparams`).

    ``neutral``: an option added to a learner after runs of it were kept, whose default leaves the learner
    as it was; at that default it is left out of a run's identity (``npgpe.experiments.grid.cell_id``), so
    the cells written before it existed are found again. ``neutral="other"``: neutral only while the
    option ``other`` is at its default too (a setting of a switch that is off)."""
    return field(default=default, metadata={"kind": "number", "low": low, "high": high, "low_open": low_open,
                                            "high_open": high_open, "integer": integer, "doc": doc,
                                            "neutral": neutral})


def choice(default, *choices, doc=""):
    """A hyper-parameter field that takes one of ``choices``."""
    return field(default=default, metadata={"kind": "choice", "choices": (default, *choices), "doc": doc})


@dataclass
class Hparams:
    """A learner's hyper-parameters: one typed field each, checked on construction.

    Subclasses declare fields with :func:`number` or :func:`choice`; a bad value raises ValueError
    with one line naming the field and its admissible values.
    """

    def __post_init__(self):
        for f in fields(self):
            meta, value = f.metadata, getattr(self, f.name)
            if meta.get("kind") == "number":
                setattr(self, f.name, _checked_number(f.name, value, meta))
            elif meta.get("kind") == "choice" and value not in meta["choices"]:
                raise ValueError(f"hyper-parameter {f.name} must be one of "
                                 f"{', '.join(map(repr, meta['choices']))}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _checked_number(key: str, value, meta) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"hyper-parameter {key} must be a number, got {value!r}")
    if meta["integer"] and float(value) != int(value):
        raise ValueError(f"hyper-parameter {key} must be an integer, got {value!r}")
    value = int(value) if meta["integer"] else float(value)
    low, high = meta["low"], meta["high"]
    below = value <= low if meta["low_open"] else value < low
    above = value >= high if meta["high_open"] else value > high
    if not math.isfinite(value) or below or above:
        lo, hi = "(" if meta["low_open"] else "[", ")" if meta["high_open"] else "]"
        raise ValueError(f"hyper-parameter {key} = {value!r} must lie in {lo}{low}, {high}{hi}")
    return value



def upper_entries(matrix: np.ndarray) -> np.ndarray:
    rows, cols = upper_indices(matrix.shape[-1])
    return matrix[..., rows, cols]


def from_upper_entries(entries: np.ndarray, m: int) -> np.ndarray:
    rows, cols = upper_indices(m)
    matrix = np.zeros(entries.shape[:-1] + (m, m))
    matrix[..., rows, cols] = entries
    return matrix


def diagonal_positions(m: int) -> np.ndarray:
    """Indices of the diagonal entries within the row-major upper-triangular entries of an m × m matrix."""
    rows, cols = upper_indices(m)
    return np.flatnonzero(rows == cols)


def ordered_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Σ_k a_k b_k over the last axis in the fixed order k = 0, 1, ...: ``add.accumulate`` adds
    sequentially (no pairwise blocking), so a row's sum depends on that row alone, whatever K."""
    return np.add.accumulate(a * b, axis=-1)[..., -1]



@runtime_checkable
class Learner(Protocol):
    """What the runner asks of a learner holding K independent trials.

    Construction: ``cls(controller, rngs, hparams)`` with the controller ψ (``n_params``,
    ``n_controls``, ``n_state``), one numpy Generator per trial and the learner's ``Hparams``.

    Stepping, one of two forms:
      parameter-based  ``ask() -> w̃ (K, n)`` controller parameters to act with for one step, then
                       ``tell(r (K,))``; the learner never calls ψ, so any controller works;
      step-based       ``act(s (K, n_state)) -> u (K, m)``, then ``learn(r (K,))``.
    Reading: ``theta`` (K, d), ``mean_params`` (K, n) = w, ``exploration_scale(theta=None)``
    (K, ·), ``hparams`` (a plain dict).
    Episodes (episodic tasks only): ``end_episodes(ended (K,) bool)`` after the feedback of the
    step at which those trials' episodes ended; the next step is the first of their next episode.
    An online learner restarts its traces there; an episodic method closes the candidate's return.
    ``episodic = True`` is set on the learner before its first step on an episodic task.
    State: ``state_dict()`` -> dict of arrays; ``load_state_dict(state)`` restores it exactly (the
    Generators are the caller's to save). Arrays keep their shapes, except those a learner names
    in an optional ``variable_shape_state`` tuple (e.g. a pickled pycma strategy, whose histories
    grow). A non-finite update raises ``DivergedError``.
    """

    n_trials: int
    theta: np.ndarray
    hparams: dict[str, Any]

    @property
    def mean_params(self) -> np.ndarray: ...

    def exploration_scale(self, theta: np.ndarray | None = None) -> np.ndarray: ...

    def state_dict(self) -> dict[str, np.ndarray]: ...

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None: ...


def load_arrays(owner, keys, state: dict[str, np.ndarray], who: str) -> None:
    """Set ``owner``'s arrays ``keys`` from ``state``, each a copy with the current one's shape and dtype;
    ValueError naming ``who`` and the first key missing or misshaped, before anything is set."""
    missing = set(keys) - set(state)
    if missing:
        raise ValueError(f"{who}: state lacks {', '.join(sorted(missing))}")
    for key in keys:
        if np.shape(state[key]) != np.shape(getattr(owner, key)):
            raise ValueError(f"{who}: state {key} must have shape {np.shape(getattr(owner, key))}, "
                             f"got {np.shape(state[key])}")
    for key in keys:
        setattr(owner, key, np.array(state[key], dtype=np.asarray(getattr(owner, key)).dtype, copy=True))


def is_parameter_based(learner) -> bool:
    """Whether ``learner`` steps by ask/tell (parameter-based) rather than act/learn."""
    return hasattr(learner, "ask") and hasattr(learner, "tell")


class LearnerBase:
    """K trials of one learner: θ (K, d), hyper-parameters and exact state round trip."""

    name = ""
    Hparams: type[Hparams] = Hparams
    _STATE = ("theta", "baseline", "steps")
    episodic = False  # set True by the runner on an episodic task

    def end_episodes(self, ended: np.ndarray) -> None:
        """The trials ``ended`` (K,) finished an episode with the last feedback (see :class:`Learner`);
        a subclass with per-episode state overrides it."""

    def __init__(self, controller, rngs, hparams: Hparams):
        rngs = list(rngs)
        if not rngs or not all(isinstance(g, np.random.Generator) for g in rngs):
            raise ValueError(f"{self.name}: rngs must be a non-empty list of numpy Generators")
        if not isinstance(hparams, self.Hparams):
            raise ValueError(f"{self.name}: hparams must be a {self.Hparams.__name__}, got {type(hparams).__name__}")
        self.hparams = hparams.to_dict()
        self.controller = controller
        self.rngs = rngs
        self.n_trials = len(rngs)
        self.n_params = controller.n_params
        self.n_controls = controller.n_controls
        self.theta = np.tile(self._initial_theta(), (self.n_trials, 1))
        self.steps = np.zeros(self.n_trials, dtype=np.int64)

    # --- what a subclass defines
    def _initial_theta(self) -> np.ndarray:
        raise NotImplementedError

    def _diagonal_of_factor(self) -> np.ndarray:
        """Positions in θ of the diagonal of C (D; σ), floored at min_std."""
        raise NotImplementedError

    def exploration_scale(self, theta: np.ndarray | None = None) -> np.ndarray:
        """√diag of the exploration covariance for θ (..., d); the learner's own θ by default."""
        raise NotImplementedError

    # --- shared
    @property
    def mean_params(self) -> np.ndarray:
        """w, the controller parameters without exploration, (K, n)."""
        return self.theta[:, :self.n_params].copy()

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every array of the learner's state (copies); the Generators are the caller's to save."""
        return {key: np.array(getattr(self, key), copy=True) for key in self._STATE}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        theta = state.get("theta")
        if theta is not None and np.asarray(theta).dtype.kind == "f" and not np.all(np.isfinite(theta)):
            raise ValueError(f"{self.name}: state theta is not finite (a run stops when θ diverges)")
        load_arrays(self, self._STATE, state, self.name)

    def _check_state(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        if s.shape != (self.n_trials, self.controller.n_state):
            raise ValueError(f"{self.name}: s must have shape ({self.n_trials}, {self.controller.n_state}), "
                             f"got {s.shape}")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"{self.name}: s is not finite in trial(s) {np.flatnonzero(~np.isfinite(s).all(1))}")
        return s

    def _check_reward(self, r) -> np.ndarray:
        r = np.asarray(r, dtype=float)
        if r.shape != (self.n_trials,):
            raise ValueError(f"{self.name}: r must have shape ({self.n_trials},), got {r.shape}")
        return r

    def _floor_exploration(self, theta: np.ndarray) -> np.ndarray:
        """θ (K, d) with the diagonal of the exploration factor raised to ≥ min_std, in place: only
        those n entries are read and written (a NaN stays NaN)."""
        diagonal = getattr(self, "_diagonal", None)
        if diagonal is None:
            diagonal = self._diagonal = np.asarray(self._diagonal_of_factor())
        theta[:, diagonal] = np.maximum(theta[:, diagonal], self.hparams["min_std"])
        return theta

    def _raise_if_not_finite(self, **arrays: np.ndarray) -> None:
        for label, array in arrays.items():
            if np.isfinite(array).all():
                continue
            finite = np.isfinite(array.reshape(self.n_trials, -1)).all(axis=1)
            if not finite.all():
                trial = int(np.flatnonzero(~finite)[0])
                raise DivergedError(f"{self.name}: {label} of trial {trial} is not finite after step "
                                    f"{int(self.steps[trial]) + 1}", trial)

    def _updated_baseline(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(b_{t−1} used at step t, b_t); b_0 := r_1."""
        used = np.where(self.steps == 0, r, self.baseline)
        rate = np.maximum(1.0 / (self.steps + 1), self.hparams["baseline_rate"])
        return used, used + rate * (r - used)


