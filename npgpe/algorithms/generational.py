"""The mechanism the episodic methods share (``Generational``): generations of candidates per trial.

Each generation a method proposes P candidate parameters per trial; candidate j is held (``ask``
returns it, ``tell(r_t)`` adds r_t to its score) and after the P-th the search distribution is
updated. On a continuing task candidate j is held H = ``horizon`` agent steps, its fitness the mean
reward of those steps, and candidate j + 1 starts where j left the robot; on an episodic task it is
held for one whole episode, its fitness that episode's return (ARS's protocol). Trials move on
independently (their episodes end at different steps). Sources and the protocol's reasons:
docs/DESIGN.md ("Episodic methods", "Episodic tasks"). The methods: ``episodic`` and ``pycma``.
"""

from __future__ import annotations

import math

import numpy as np

from npgpe.algorithms.base import DivergedError, LearnerBase, number


def nes_population(n: int) -> int:
    """λ = 4 + ⌊3 ln n⌋ (Schaul et al. 2011; Glasmachers et al. 2010): the NES methods' population, and
    npg-w-episodic's with ``samples`` = 0."""
    return 4 + int(math.floor(3.0 * math.log(n)))


def horizon_field():
    return number(100, 1, integer=True, doc="H: agent steps each candidate is held for (leaderboard grid: 50, 100, 200)")


def init_mean_field():
    return number(0.0, doc="w₀: every entry of the initial mean")


class Generational(LearnerBase):
    """Ask/tell over generations of P candidates held H agent steps each (module docstring).

    A subclass defines ``_population_size``, ``_start`` (the initial distribution per trial),
    ``_propose(k)`` (trial k's P candidates (P, n), drawn from ``rngs[k]``), ``_update(k, fitness)``
    (trial k's new distribution from the fitness (P,) of its candidates; returns the changed state
    arrays' rows), ``_mean(k)``, ``_theta(k)`` (θ: the mean first, then what sets the exploration)
    and ``_scale_of(θ)`` (√diag of the search covariance from θ, for the recorder).

    ``scale_powers`` names the hyper-parameters that carry the scale of the parameter space, each with
    the power of s it goes with: with each multiplied by s^power and the fitness read at w/s, every
    candidate is s times the candidate of the unscaled run (the update is equivariant under w → s·w;
    tested). The leaderboard's pilot uses it to find the scale a task needs (tools/leaderboard_pilot.py).
    """

    # a subclass appends the arrays of its search distribution
    _STATE = ("steps", "generations", "candidates", "score_sums", "candidate", "held", "has_candidates",
              "has_ask")

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        self.horizon = self.hparams["horizon"]
        self.population_size = self._population_size()
        K, P, n = self.n_trials, self.population_size, self.n_params
        self.generations = np.zeros(K, dtype=np.int64)
        self.candidates = np.zeros((K, P, n))
        self.score_sums = np.zeros((K, P))
        self.candidate = np.zeros(K, dtype=np.int64)  # j per trial
        self.held = np.zeros(K, dtype=np.int64)  # steps candidate j has been held
        self.has_candidates = np.zeros(K, dtype=bool)
        self.has_ask = np.array(False)
        self.shift = float(self.hparams.get("shift", 0.0))
        self._start()
        self.theta = self._all(self._theta)

    # --- what a subclass defines
    def _population_size(self) -> int:
        raise NotImplementedError

    def _start(self) -> None:
        raise NotImplementedError

    def _propose(self, k: int) -> np.ndarray:
        raise NotImplementedError

    def _update(self, k: int, fitness: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _mean(self, k: int) -> np.ndarray:
        raise NotImplementedError

    def _scale_of(self, theta: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _theta(self, k: int) -> np.ndarray:
        raise NotImplementedError

    # --- the learner protocol
    def _initial_theta(self) -> np.ndarray:
        return np.zeros(self.n_params)  # replaced by _theta once the distribution exists

    def _diagonal_of_factor(self) -> np.ndarray:
        return np.array([], dtype=int)

    def _all(self, per_trial) -> np.ndarray:
        return np.stack([per_trial(k) for k in range(self.n_trials)])

    @property
    def mean_params(self) -> np.ndarray:
        """The mean of the search distribution (K, n): the controller parameters without exploration."""
        return self._all(self._mean)

    def exploration_scale(self, theta=None) -> np.ndarray:
        """√diag of the search covariance for θ (..., d) (each method's ``_theta`` layout), (..., n);
        the current distribution's (K, n) by default."""
        return self._scale_of(np.asarray(self.theta if theta is None else theta, dtype=float))

    def ask(self) -> np.ndarray:
        """w̃ (K, n): each trial's held candidate; a trial's new generation is proposed when its last
        one ended."""
        for k in np.flatnonzero(~self.has_candidates):
            self.candidates[k] = self._propose(k)
        self.has_candidates[:] = True
        self.has_ask = np.array(True)
        return self.candidates[np.arange(self.n_trials), self.candidate].copy()

    def tell(self, r) -> None:
        """Add r_t (− shift) to the held candidate's score; on a continuing task, after H steps close
        it (fitness F_j = (1/H) Σ r_t)."""
        r = self._check_reward(r)
        if not self.has_ask:
            raise ValueError(f"{self.name}: tell() needs a preceding ask()")
        if not np.all(np.isfinite(r)):
            trial = int(np.flatnonzero(~np.isfinite(r))[0])
            raise DivergedError(f"{self.name}: reward of trial {trial} is not finite at step {int(self.steps[trial]) + 1}", trial)
        self.score_sums[np.arange(self.n_trials), self.candidate] += r - self.shift if self.shift else r
        self.held = self.held + 1
        self.steps = self.steps + 1
        self.has_ask = np.array(False)
        if not self.episodic:
            self._close(self.held >= self.horizon, self.horizon)

    def end_episodes(self, ended: np.ndarray) -> None:
        """Close the held candidate of the trials whose episode ended: its fitness is the return."""
        self._close(ended, 1)

    def _close(self, done: np.ndarray, divisor: int) -> None:
        """Move the trials ``done`` to their next candidate; those that held their P-th update their
        distribution from the fitness F_j = score_j / divisor."""
        if not done.any():
            return
        last = done & (self.candidate + 1 >= self.population_size)
        self.candidate = np.where(done & ~last, self.candidate + 1, self.candidate)
        self.held = np.where(done, 0, self.held)
        trials = np.flatnonzero(last)
        updates = [self._update(k, self.score_sums[k] / divisor) for k in trials]
        for k, update in zip(trials, updates):
            for label, value in update.items():
                if not np.all(np.isfinite(value)):
                    raise DivergedError(f"{self.name}: {label} of trial {k} is not finite after step "
                                        f"{int(self.steps[k])}", int(k))
        self._commit(trials, updates)
        self.score_sums[last] = 0.0
        self.candidate[last] = 0
        self.generations = self.generations + last
        self.has_candidates = self.has_candidates & ~last

    def _commit(self, trials: np.ndarray, updates: list[dict[str, np.ndarray]]) -> None:
        """Store each updated trial's new state arrays and its θ row."""
        for k, update in zip(trials, updates):
            for key, value in update.items():
                getattr(self, key)[k] = value
            self.theta[k] = self._theta(k)

    def load_state_dict(self, state) -> None:
        super().load_state_dict(state)
        self.theta = self._all(self._theta)

    def _positive(self, name: str, value: int, low: int, rule: str) -> int:
        if value < low:
            raise ValueError(f"{self.name}: hyper-parameter {name} must be 0 ({rule}) or ≥ {low}, got {value}")
        return value


class FixedSpread:
    """θ = w for a method whose search distribution has a fixed spread (hyper-parameter ``_fixed_std``)."""

    _fixed_std = ""

    def _mean(self, k):
        return self.weights[k].copy()

    def _scale_of(self, theta):
        return np.full(theta.shape[:-1] + (self.n_params,), self.hparams[self._fixed_std])

    def _theta(self, k):
        return self.weights[k].copy()


class MeanAndStd:
    """θ = [μ, σ] for a method whose search distribution is Π_i N(μ_i, σ_i²)."""

    def _mean(self, k):
        return self.mu[k].copy()

    def _scale_of(self, theta):
        return theta[..., self.n_params:].copy()

    def _theta(self, k):
        return np.concatenate([self.mu[k], self.sigma[k]])
