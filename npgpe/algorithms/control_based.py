"""Control-based exploration: NPG(u) and VPG(u), the paper's comparison learners (section 4).

π_U(u|s, θ) = N(ψ(s, w), DᵀD), θ = [w, upper-triangular entries of D row by row], of dimension
n + m(m+1)/2. Step-based: ``act(s) -> u`` draws the control and its eligibility, ``learn(r)`` is
the GPOMDP update. NPG(u) preconditions with the online Fisher estimate of eq. (3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npgpe.algorithms.base import diagonal_positions, from_upper_entries, number, ordered_dot, upper_entries
from npgpe.algorithms.distributions import CholeskyGaussian
from npgpe.algorithms.gpomdp import GPOMDP, GPOMDPHparams
from npgpe.algorithms.registry import register_learner


@dataclass
class NPGUHparams(GPOMDPHparams):
    """NPG(u): the GPOMDP hyper-parameters, the ridge λ of eq. (3) and the Fisher's forgetting rate κ."""

    fisher_ridge: float = number(1e-3, 0.0, low_open=True, doc="λ of eq. (3)")
    fisher_rate: float = number(0.0, 0.0, 1.0, doc="κ: eq. (3) averages with weight max(1/t, κ) (0: the paper's "
                                                   "1/t; κ > 0 is beyond the paper, docs/FALLS.md)")
    trust_kl: float = number(0.0, 0.0, doc="δ: θ stays within ½(θ − θ_a)ᵀF_t(θ − θ_a) ≤ δ of the anchor θ_a "
                                           "(0: no bound, the paper's; beyond the paper, docs/FALLS.md)", neutral=True)
    trust_window: int = number(1000, 1, integer=True, doc="N: the anchor θ_a is θ of every N-th step",
                               neutral="trust_kl")


class ControlExploration:
    """π_U(u|s, θ) = N(ψ(s, w), DᵀD), θ = [w, upper-triangular entries of D]. Step-based: act / learn."""

    _DRAW, _FEEDBACK = "act", "learn"

    def act(self, s) -> np.ndarray:
        u, self.eligibility = self._sample(self._check_state(s))
        self.has_eligibility = np.array(True)
        return u

    def learn(self, r) -> None:
        self.reinforce(r)

    def _initial_theta(self) -> np.ndarray:
        m = self.n_controls
        return np.concatenate([np.full(self.n_params, self.hparams["init_mean"]),
                               upper_entries(self.hparams["init_std"] * np.eye(m))])

    def _diagonal_of_factor(self) -> np.ndarray:
        return self.n_params + diagonal_positions(self.n_controls)

    def _factor(self, theta=None) -> np.ndarray:
        theta = self.theta if theta is None else theta
        return from_upper_entries(theta[..., self.n_params:], self.n_controls)

    def exploration_scale(self, theta=None) -> np.ndarray:
        factor = self._factor(theta)
        return np.sqrt(ordered_dot(np.swapaxes(factor, -1, -2), np.swapaxes(factor, -1, -2)))

    def _sample(self, s):
        """u_t ~ N(ψ(s_t, w), DᵀD), g_t = ∇_θ log π = [(∂ψ/∂w)ᵀ Σ⁻¹(u − ψ), ∇_D log π]."""
        w = self.theta[:, :self.n_params]
        control, jacobian = self.controller.value_and_jacobian(s, w)
        pi = CholeskyGaussian.from_parts(control, self._factor())
        u, xi = pi.sample(self.rngs)
        grad_control, grad_factor = pi.grad_log_prob(u, xi)
        grad_w = jacobian[:, 0, :] * grad_control[:, 0, None]
        for i in range(1, self.n_controls):
            grad_w = grad_w + jacobian[:, i, :] * grad_control[:, i, None]
        return u, np.concatenate([grad_w, upper_entries(grad_factor)], axis=-1)


class VPGU(ControlExploration, GPOMDP):
    """VPG(u): GPOMDP with control-based Gaussian exploration and the vanilla eligibility."""

    name = "vpg-u"


class NPGU(ControlExploration, GPOMDP):
    """NPG(u): g_t = F_t⁻¹∇log π with F_t the online FIM estimate of eq. (3), solved each step.

    Eq. (3) weighs step t by 1/t, an average over every policy so far; with κ > 0 the weight is
    max(1/t, κ), so F_t forgets policies older than about 1/κ steps and follows the current one
    (beyond the paper: with 1/t, F_t lags a shrinking exploration std and the steps outgrow it).
    """

    name = "npg-u"
    Hparams = NPGUHparams
    _STATE = GPOMDP._STATE + ("fisher",)

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        d = self.theta.shape[1]
        self.fisher = np.zeros((self.n_trials, d, d))
        self._ridge = self.hparams["fisher_ridge"] * np.eye(d)  # λI of eq. (3)
        self._rate = self.hparams["fisher_rate"]  # κ
        self._fisher_now = self.fisher  # F_t of the step under way, for limit_step
        self._bounded = self.hparams["trust_kl"] > 0.0
        self.anchor = self.theta.copy()  # θ_a of the trust region
        if self._bounded:  # state only where it is used: an unbounded learner's checkpoints are as before
            self._STATE = self._STATE + ("anchor",)

    def precondition(self, eligibility):
        rate = np.maximum(1.0 / (self.steps + 1).astype(float), self._rate)[:, None, None]  # 1/t, or κ once t > 1/κ
        outer = eligibility[:, :, None] * eligibility[:, None, :]
        # eq. (3): F_t = (1 − 1/t) F_{t−1} + (1/t)(∇log π ∇log πᵀ + λI), with max(1/t, κ) for 1/t
        fisher = (1.0 - rate) * self.fisher + rate * (outer + self._ridge)
        natural = np.linalg.solve(fisher, eligibility[:, :, None])[:, :, 0]
        self._fisher_now = fisher
        return natural, {"fisher": fisher}

    def limit_step(self, step):
        """With δ = trust_kl > 0: θ + Δθ pulled back toward θ_a along θ + Δθ − θ_a until
        ½(θ − θ_a)ᵀF_t(θ − θ_a) ≤ δ, unchanged inside the region. With κ > 0, F_t is the Fisher of the
        last ~1/κ steps' policies, so this is about the KL between the anchor's policy and the new one to
        second order. The floor on D's diagonal (``min_std``), applied after, may leave θ just outside."""
        if not self._bounded:
            return step
        delta = self.hparams["trust_kl"]
        away = self.theta + step - self.anchor
        kl = 0.5 * ordered_dot(away, ordered_dot(self._fisher_now, away[:, None, :]))  # row by row, whatever K
        outside = kl > delta
        if not outside.any():
            return step
        pulled = self.anchor + np.sqrt(delta / np.where(outside, kl, 1.0))[:, None] * away - self.theta
        return np.where(outside[:, None], pulled, step)  # inside: Δθ itself, not its round trip through θ_a

    def _limits_step(self) -> bool:
        return self._bounded

    def reinforce(self, r, move: bool = True) -> None:
        super().reinforce(r, move)
        if self._bounded:  # θ_a ← θ every N steps
            renew = (self.steps % self.hparams["trust_window"]) == 0
            self.anchor = np.where(renew[:, None], self.theta, self.anchor)


register_learner("npg-u", NPGU)
register_learner("vpg-u", VPGU)
