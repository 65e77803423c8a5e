"""The GPOMDP core (section 2.3 of the paper) shared by the parameter-based and control-based learners.

Each step t, with the eligibility g_t that the learner's draw produced:

    z̃_t = β z̃_{t−1} + g_t                 eligibility trace, β = 0.9 as in the paper
    θ   ← θ + α (r_t − b) z̃_t              b: the reinforcement baseline (``reward_baselines``)

θ = ⟨w, exploration factor⟩; the factor's step is α · ``exploration_step`` (1: the paper's single α)
and its diagonal is kept ≥ ``min_std`` after every update. A non-finite θ or trace raises
``DivergedError`` naming the learner and the trial, before any state changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npgpe.algorithms import compiled
from npgpe.algorithms.base import Hparams, LearnerBase, choice, number
from npgpe.algorithms.reward_baselines import KINDS as BASELINE_KINDS
from npgpe.algorithms.reward_baselines import make_baseline


@dataclass
class GPOMDPHparams(Hparams):
    """Hyper-parameters of the GPOMDP learners (npg-w, npg-w-diag, vpg-w, vpg-u)."""

    alpha: float = number(0.01, 0.0, low_open=True, doc="α, step size")
    beta: float = number(0.9, 0.0, 1.0, high_open=True, doc="β, eligibility-trace discount (paper: 0.9)")
    baseline_rate: float = number(0.01, 0.0, 1.0, low_open=True, doc="κ, the baseline's smallest averaging rate")
    init_mean: float = number(0.0, doc="w₀, every entry of the initial controller parameters")
    init_std: float = number(0.5, 0.0, low_open=True, doc="σ₀, initial C = σ₀I (D = σ₀I; σ = σ₀)")
    min_std: float = number(1e-3, 0.0, low_open=True, doc="floor on the diagonal of C (D; σ)")
    exploration_step: float = number(1.0, 0.0, doc="α_C / α: step of the exploration factor relative to w's "
                                                  "(paper: 1)")
    baseline: str = choice(BASELINE_KINDS[0], *BASELINE_KINDS[1:],
                           doc="b: one of npgpe.algorithms.reward_baselines.KINDS")


class GPOMDP(LearnerBase):
    """θ ← θ + α (r_t − b) z̃_t, z̃_t = β z̃_{t−1} + g_t; g_t from the subclass's draw (``ask`` or ``act``).

    Named pieces a subclass may replace: ``precondition(g)`` (npg-u's F_t⁻¹) and ``limit_step(Δθ)``
    (npg-w-bounded's bound on C's change).
    """

    Hparams = GPOMDPHparams
    _DRAW, _FEEDBACK = "act", "learn"
    _STATE = ("theta", "steps", "trace", "eligibility", "has_eligibility")

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        self.reward_baseline = make_baseline(self.hparams["baseline"], self.n_trials, self.theta.shape[1],
                                             self.hparams["baseline_rate"], self.hparams["beta"])
        self.trace = np.zeros_like(self.theta)
        self.eligibility = np.zeros_like(self.theta)
        # α for w, α · exploration_step for the exploration factor (C, D or σ)
        self.step_sizes = np.full(self.theta.shape[1], self.hparams["alpha"])
        self.step_sizes[self.n_params:] *= self.hparams["exploration_step"]
        self.beta = self.hparams["beta"]
        self.has_eligibility = np.array(False)

    @property
    def baseline(self) -> np.ndarray:
        """b from the steps so far: (K,), or (K, d) for "optimal-per-parameter"."""
        return self.reward_baseline.estimate()

    def state_dict(self) -> dict[str, np.ndarray]:
        baseline = {f"baseline/{key}": value for key, value in self.reward_baseline.state_dict().items()}
        return {**super().state_dict(), **baseline}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        prefix = "baseline/"
        self.reward_baseline.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
        super().load_state_dict(state)

    def end_episodes(self, ended: np.ndarray) -> None:
        """z̃ ← 0 for the trials whose episode ended: the next step's trace is its own g_t (and the
        optimal baseline's trace q restarts the same way)."""
        self.trace = np.where(ended[:, None], 0.0, self.trace)
        self.reward_baseline.end_episodes(ended)

    def precondition(self, eligibility: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """g_t from the draw's eligibility, and any state it updates (npg-u's F_t); here unchanged."""
        return eligibility, {}

    def limit_step(self, step: np.ndarray) -> np.ndarray:
        """Δθ as applied; the paper's rule applies α (r_t − b) z̃_t unchanged."""
        return step

    def reinforce(self, r, move: bool = True) -> None:
        """z̃_t = β z̃_{t−1} + g_t, θ ← θ + α (r_t − b) z̃_t with the g_t of the last draw.

        ``move=False`` advances everything but θ (the trace, b, npg-u's F_t): the estimator of a frozen
        controller, for measuring it (tools/crawler_mechanism.py).
        """
        r = self._check_reward(r)
        if not self.has_eligibility:
            raise ValueError(f"{self.name}: {self._FEEDBACK}() needs a preceding {self._DRAW}()")
        eligibility, updated = self.precondition(self.eligibility)
        baseline_used = self.reward_baseline.value(r)  # b_{t−1}; r_1 at the first step
        if move and self._fused_update(baseline_used, eligibility):
            theta, trace = np.empty_like(self.theta), np.empty_like(self.trace)
            advantage = np.ascontiguousarray(r - baseline_used[:, 0])
            finite = compiled.gpomdp_step(self.theta, self.trace, eligibility, self.beta, advantage, self.step_sizes,
                                          theta, trace)
            theta = self._floor_exploration(theta)  # diag ≥ min_std; then the numpy path's check, where needed
            if not finite and np.count_nonzero(np.isfinite(theta)) != theta.size:
                self._raise_if_not_finite(trace=trace, theta=theta)
            self._commit(r, eligibility, theta, trace, updated)
            return
        trace = np.multiply(self.trace, self.beta)
        trace += eligibility  # z̃_t = β z̃_{t−1} + g_t
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite θ is caught just below
            if move:
                step = (r[:, None] - baseline_used) * self.step_sizes
                step = self.limit_step(np.multiply(step, trace, out=step))  # α (r_t − b) z̃_t
                theta = self._floor_exploration(np.add(self.theta, step, out=step))  # diag ≥ min_std
            else:
                theta = self._floor_exploration(self.theta.copy())
        if np.count_nonzero(np.isfinite(theta)) != theta.size:  # a non-finite z̃ makes θ non-finite too
            self._raise_if_not_finite(trace=trace, theta=theta)
        self._commit(r, eligibility, theta, trace, updated)

    def _commit(self, r, eligibility, theta, trace, updated) -> None:
        """The step's new state, once it is known to be finite."""
        self.reward_baseline.update(r, eligibility)
        self.theta, self.trace = theta, trace
        for key, value in updated.items():
            setattr(self, key, value)
        self.steps += 1
        self.has_eligibility = np.array(False)

    def _fused_update(self, baseline_used: np.ndarray, eligibility: np.ndarray) -> bool:
        """Whether this step's θ and z̃ can come from ``compiled.gpomdp_step`` (the same numbers): numba
        installed, a large θ, one baseline number per trial, the paper's unlimited step, and the shapes
        the kernel indexes without bounds checks."""
        return (self.theta.shape[1] >= compiled.COMPILED_FROM and compiled.available()
                and baseline_used.shape == (self.n_trials, 1) and not self._limits_step()
                and eligibility.shape == self.theta.shape == self.trace.shape)

    def _limits_step(self) -> bool:
        """Whether ``limit_step`` may change a step (then the fused kernel, which applies it whole, is not used)."""
        return type(self).limit_step is not GPOMDP.limit_step or "limit_step" in vars(self)
