"""NPG(w) = NPGPE, Algorithm 1 of the paper, and its variants (parameter-based exploration).

    npg-w (= npgpe)  w̃ ~ N(w, CᵀC), g = F⁻¹∇log μ by eq. (5)       Algorithm 1
    npg-w-diag       w̃ ~ Π N(w_i, σ_i²), g = (w̃ − w, ½(ξ² − 1)σ)   the O(n) variant of section 3.3
    npg-w-bounded    Algorithm 1 with ‖ΔC‖_F ≤ κ‖C‖_F per update    beyond the paper
    npg-w-lowrank    w̃ ~ N(w, D² + UUᵀ), U of n × k, g = F⁻¹∇log μ  beyond the paper: O(n k²) per step
    npg-w-episodic   one w̃ held per episode (or H steps), eq. (5)   beyond the paper
                     on its return; optionally antithetic pairs
    vpg-w            w̃ ~ N(w, CᵀC), g = ∇log μ                       the vanilla baseline of section 4

θ = ⟨w, C⟩ of dimension n(n+3)/2 in the layout of ``distributions.flatten_cholesky``
([w, σ] of dimension 2n for the diagonal variant). The learners never evaluate the controller ψ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npgpe.algorithms.base import DivergedError, Hparams, diagonal_positions, number, ordered_dot
from npgpe.algorithms.distributions import (CholeskyGaussian, DiagonalGaussian, flatten_cholesky,
                                            natural_cholesky_gradient, vanilla_cholesky_gradient)
from npgpe.algorithms.generational import Generational, horizon_field, init_mean_field, nes_population
from npgpe.algorithms.gpomdp import GPOMDP, GPOMDPHparams
from npgpe.algorithms.lowrank import LowRankGaussian
from npgpe.algorithms.registry import register_learner


class NPGW(GPOMDP):
    """NPG(w) = NPGPE (Algorithm 1), K trials at once. Each agent step:

        ask()      line 3  ξ_t ~ N(0, I),  w̃_t = Cᵀξ_t + w
                   line 5  g_t = F_θ⁻¹∇_θ log μ(w̃_t|θ) = (w̃_t − w, eq. (5))
        (caller)   line 4  u_t = ψ(s_t, w̃_t), observe r_t
        tell(r_t)  line 6  z̃_t = β z̃_{t−1} + g_t
                   line 7  θ ← θ + α (r_t − b) z̃_t          (``GPOMDP.reinforce``)

    A variant replaces one named piece: ``draw`` (the distribution and its eligibility) or
    ``limit_step`` (the step as applied).
    """

    name = "npg-w"
    _DRAW, _FEEDBACK = "ask", "tell"
    distribution = CholeskyGaussian

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        self._xi = np.empty((self.n_trials, self.n_params))

    def ask(self) -> np.ndarray:
        """w̃_t (K, n) to act with for one step; keeps g_t for ``tell``."""
        w_tilde, self.eligibility = self.draw()
        self.has_eligibility = np.array(True)
        return w_tilde

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        """Algorithm 1, lines 3 and 5: (w̃_t, g_t in θ's layout)."""
        n, xi = self.n_params, self._xi
        w, chol = self.theta[:, :n], self.theta[:, n:]  # w and C's upper triangle, row by row
        for row, rng in zip(xi, self.rngs):
            rng.standard_normal(out=row)  # line 3: ξ_t ~ N(0, I), trial k's draws from its own Generator
        g = np.empty_like(self.theta)
        c_xi, _ = natural_cholesky_gradient(xi, chol, out=g[:, n:])  # Cᵀξ_t, and eq. (5) into g's C part
        w_tilde = c_xi + w  # line 3: w̃_t = Cᵀξ_t + w
        np.subtract(w_tilde, w, out=g[:, :n])  # line 5: F⁻¹∇_w log μ = w̃_t − w
        return w_tilde, g

    def tell(self, r) -> None:
        """Algorithm 1, lines 6–7 with the g_t of the last ``ask``."""
        self.reinforce(r)

    def _initial_theta(self) -> np.ndarray:
        n = self.n_params
        return flatten_cholesky(np.full(n, self.hparams["init_mean"]), self.hparams["init_std"] * np.eye(n))

    def _diagonal_of_factor(self) -> np.ndarray:
        return self.n_params + diagonal_positions(self.n_params)

    def exploration_scale(self, theta=None) -> np.ndarray:
        return self.distribution.from_theta(self.theta if theta is None else theta, self.n_params).std


class VPGW(NPGW):
    """VPG(w): Algorithm 1 with the vanilla eligibility ∇_θ log μ(w̃_t|θ) in place of eq. (5)."""

    name = "vpg-w"

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        n, xi = self.n_params, self._xi
        for row, rng in zip(xi, self.rngs):
            rng.standard_normal(out=row)  # ξ_t ~ N(0, I)
        c_xi, grad_mean, grad_chol = vanilla_cholesky_gradient(xi, self.theta[:, n:])
        return c_xi + self.theta[:, :n], np.concatenate([grad_mean, grad_chol], axis=-1)  # w̃_t, ∇_θ log μ


class NPGWDiagonal(NPGW):
    """NPG(w) with μ = Π_i N(w_i, σ_i²): g_t = (w̃ − w, ½(ξ² − 1)σ), O(n) per step."""

    name = "npg-w-diag"
    distribution = DiagonalGaussian

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        mu = DiagonalGaussian.from_theta(self.theta, self.n_params)
        w_tilde, xi = mu.sample(self.rngs)
        return w_tilde, np.concatenate(mu.natural_grad_log_prob(w_tilde, xi), axis=-1)

    def _initial_theta(self) -> np.ndarray:
        n = self.n_params
        return np.concatenate([np.full(n, self.hparams["init_mean"]), np.full(n, self.hparams["init_std"])])

    def _diagonal_of_factor(self) -> np.ndarray:
        return self.n_params + np.arange(self.n_params)


@dataclass
class BoundedHparams(GPOMDPHparams):
    """NPG(w) with a bound κ on the relative change of the exploration factor per update."""

    max_relative_change: float = number(0.2, 0.0, low_open=True,
                                        doc="κ: ‖ΔC‖_F ≤ κ‖C‖_F per update (evotorch's and evosax's PGPE cap σ at 20 %)")


class NPGWBounded(NPGW):
    """Beyond the paper: NPG(w) whose C moves by at most κ of itself per update.

    The step of C, α_C (r_t − b) z̃_C, is scaled by min(1, κ‖C‖_F / ‖ΔC‖_F) per trial; w's step is
    Algorithm 1's (PGPE implementations bound σ's change so; docs/RESULTS.md says why).
    """

    name = "npg-w-bounded"
    Hparams = BoundedHparams

    def limit_step(self, step):
        n, kappa = self.n_params, self.hparams["max_relative_change"]
        factor_step = step[:, n:]
        size = np.sqrt(ordered_dot(factor_step, factor_step))
        allowed = kappa * np.sqrt(ordered_dot(self.theta[:, n:], self.theta[:, n:]))
        scale = np.where(size > allowed, allowed / np.where(size > 0, size, 1.0), 1.0)
        return np.concatenate([step[:, :n], scale[:, None] * factor_step], axis=1)


@dataclass
class LowRankHparams(GPOMDPHparams):
    """NPG(w) with a diagonal-plus-low-rank exploration covariance."""

    rank: int = number(2, 1, integer=True, doc="k, the columns of U: Σ = D² + UUᵀ")
    init_rank_std: float = number(0.1, 0.0, low_open=True,
                                  doc="ε: U₀ = ε σ₀ Z, Z a fixed standard-normal n × k matrix (U = 0 is singular)")
    cg_iterations: int = number(64, 1, integer=True, doc="most conjugate-gradient steps of F⁻¹∇ log μ per draw "
                                                         "(10⁻⁹ takes about 8–16 for k = 2, up to 64 for k = 5)")
    # λ: undamped (0), D² + UUᵀ's redundant directions (a column of U along an axis duplicates d) take
    # outsized steps and θ runs away within a few hundred crawler steps; 1e-2 of {1e-3, 1e-2, 1e-1} on the
    # crawler, seed 7, 4 trials × 20 000 steps (docs/SUITE.md, "Variants for scale")
    damping: float = number(1e-2, 0.0, doc="λ: (F + λ f̄ I)⁻¹∇ log μ, f̄ the mean of F's diagonal (0: F⁻¹)")


#: The seed of the fixed matrix Z in U₀ = ε σ₀ Z: θ₀ is one point for every trial and run, as for every learner.
LOW_RANK_INIT_SEED = 0


class NPGWLowRank(NPGW):
    """Beyond the paper: Algorithm 1 with μ(w̃|θ) = N(w, Σ), Σ = D² + UUᵀ (``LowRankGaussian``), θ = ⟨w, d, U⟩
    of dimension n(k + 2). Each step, per trial:

        ξ ~ N(0, I_n), η ~ N(0, I_k),  δ = d ⊙ ξ + Uη,  w̃_t = w + δ        (line 3: O(n k))
        g_t = (δ, F_{d,U}⁻¹ ∇_{d,U} log μ(w̃_t|θ))                          (line 5: the natural gradient)

    with w's part exact as in eq. (5) and (d, U)'s by conjugate gradients on the exact Fisher, damped
    (about 8 to 16 O(n k²) products reach rounding for k = 2, whatever n); lines 6–7 are
    Algorithm 1's. It holds k + 2 numbers per controller weight where NPG(w) holds (n + 3)/2.
    """

    name = "npg-w-lowrank"
    Hparams = LowRankHparams

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        self._xi = np.empty((self.n_trials, self.n_params + self.hparams["rank"]))  # (ξ, η) of each trial

    def _split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.n_params
        return theta[..., :n], theta[..., n:2 * n], theta[..., 2 * n:].reshape(*theta.shape[:-1], n, self.hparams["rank"])

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        n, xi = self.n_params, self._xi
        for row, rng in zip(xi, self.rngs):
            rng.standard_normal(out=row)  # (ξ, η) ~ N(0, I_{n+k}), trial k's draws from its own Generator
        w_tilde, g = np.empty((self.n_trials, n)), np.empty_like(self.theta)
        for k, (theta, draw) in enumerate(zip(self.theta, xi)):  # trial by trial: its numbers are its own
            w, d, U = self._split(theta)
            delta = d * draw[:n] + U @ draw[n:]  # line 3: w̃ − w = Dξ + Uη
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                try:
                    x_d, x_U = LowRankGaussian(w, d, U).natural_gradient(delta, self.hparams["cg_iterations"],
                                                                         self.hparams["damping"])
                except np.linalg.LinAlgError:  # Σ's Woodbury solve overflowed: θ ran away
                    x_d = x_U = np.array(np.nan)
            if not (np.all(np.isfinite(x_d)) and np.all(np.isfinite(x_U))):
                raise DivergedError(f"{self.name}: the exploration covariance D² + UUᵀ of trial {k} ran away "
                                    f"(its natural gradient is not finite) at step {int(self.steps[k]) + 1}", int(k))
            w_tilde[k] = w + delta
            g[k, :n], g[k, n:2 * n], g[k, 2 * n:] = delta, x_d, x_U.ravel()  # line 5
        return w_tilde, g

    def _initial_theta(self) -> np.ndarray:
        n, k, h = self.n_params, self.hparams["rank"], self.hparams
        z = np.random.default_rng(LOW_RANK_INIT_SEED).standard_normal((n, k))
        return np.concatenate([np.full(n, h["init_mean"]), np.full(n, h["init_std"]),
                               (h["init_rank_std"] * h["init_std"] * z).ravel()])

    def _diagonal_of_factor(self) -> np.ndarray:
        return self.n_params + np.arange(self.n_params)

    def exploration_scale(self, theta=None) -> np.ndarray:
        """√diag Σ = √(d² + Σ_j U_ij²)."""
        _, d, U = self._split(self.theta if theta is None else np.asarray(theta, dtype=float))
        return np.sqrt(d * d + np.sum(U * U, axis=-1))


@dataclass
class EpisodicHparams(Hparams):
    """Episodic NPG(w): one draw per episode (beyond the paper)."""

    horizon: int = horizon_field()
    samples: int = number(1, 0, integer=True, doc="draws ξ_j per update (each held one episode, or H steps); 0: NES's "
                          "population λ = 4 + ⌊3 ln n⌋ in all (⌈λ/2⌉ pairs with symmetric)")
    symmetric: int = number(0, 0, 1, integer=True, doc="1: each draw is also held as −ξ_j (antithetic pairs)")
    alpha: float = number(0.1, 0.0, low_open=True, doc="α, step size")
    exploration_step: float = number(1.0, 0.0, doc="α_C / α: step of C relative to w's (paper: 1)")
    baseline_rate: float = number(0.1, 0.0, 1.0, low_open=True, doc="ρ: b ← b + ρ (mean fitness − b)")
    normalise_advantages: int = number(0, 0, 1, integer=True, neutral=True,
                                       doc="1: each F_j − b divided by the running RMS √v of F − b (v ← v + ρ "
                                           "(mean_j (F_j − b)² − v)), so that α is free of the return's scale "
                                           "(both registered forms); 0: raw F_j − b, as runs stored before it")
    init_mean: float = init_mean_field()
    init_std: float = number(0.5, 0.0, low_open=True, doc="σ₀, initial C = σ₀I")
    min_std: float = number(1e-3, 0.0, low_open=True, doc="floor on the diagonal of C")


class NPGWEpisodic(Generational):
    """Beyond the paper: NPG(w) with one sample held per episode (issue "NPGPE in high dimensions").

    Each update, per trial: ξ_j ~ N(0, I) for j = 1..P (with ``symmetric``, the pairs ξ_j, −ξ_j),
    w̃_j = w + Cᵀξ_j held for one whole episode (H agent steps on a continuing task), fitness F_j its
    return (mean reward); with g_j = F_θ⁻¹∇_θ log μ(w̃_j|θ) = (w̃_j − w, eq. (5)) and b a moving
    average of the fitness (the first generation's mean to start),

        v ← v + ρ (mean_j (F_j − b)² − v)         (v starts at the first generation's mean_j (F_j − b)²)
        θ ← θ + α (1/P) Σ_j ((F_j − b)/√v) g_j    (C's part scaled by exploration_step; diag C ≥ min_std)
        b ← b + ρ (mean_j F_j − b)

    i.e. Algorithm 1 with β = 0 and the step taken per episode on its return, not per agent step on
    r_t. With antithetic pairs the w part is (F₊ − F₋) Cᵀξ (b cancels) and the C part
    (F₊ + F₋ − 2b) eq. (5)(ξ), since eq. (5) is even in ξ.

    √v (``normalise_advantages``, beyond the paper as the rest) is the scale of the advantages, so α is a step in
    units of eq. (5) whatever the task's returns: on the raw F_j − b (``normalise_advantages=0``) the α that learns
    differed about a hundredfold between Swimmer and Hopper (docs/SUITE.md), beyond the tuning grid's
    two decades. v includes the generation it steps on, so |F_j − b|/√v ≤ √(P/ρ); v = 0 takes no step.
    Raw (``normalise_advantages=0``), v is not kept (it stays NaN): the step is the earlier code's.
    """

    name = "npg-w-episodic"
    Hparams = EpisodicHparams
    _STATE = Generational._STATE + ("params", "draws", "baseline", "square")

    def _draws(self) -> int:
        """ξ_j drawn per update: ``samples``, or with 0 the NES population λ = 4 + ⌊3 ln n⌋ (Schaul et al. 2011),
        halved (rounded up) into pairs when ``symmetric``."""
        h = self.hparams
        if h["samples"]:
            return h["samples"]
        population = nes_population(self.n_params)
        return -(-population // 2) if h["symmetric"] else population

    def _population_size(self) -> int:
        return self._draws() * (2 if self.hparams["symmetric"] else 1)

    def _start(self) -> None:
        K, n, P = self.n_trials, self.n_params, self.population_size
        start = flatten_cholesky(np.full(n, self.hparams["init_mean"]), self.hparams["init_std"] * np.eye(n))
        self.params = np.tile(start, (K, 1))  # θ = ⟨w, C⟩, C packed row by row
        self.draws = np.zeros((K, P, n))  # ξ_j of the generation held (its g_j are recomputed at the update)
        self.baseline = np.full(K, np.nan)
        self.square = np.full(K, np.nan)  # v, the running mean of (F − b)²

    def _propose(self, k):
        n, h = self.n_params, self.hparams
        xi = self.rngs[k].standard_normal((self._draws(), n))
        if h["symmetric"]:
            xi = np.stack([xi, -xi], axis=1).reshape(-1, n)  # ξ_1, −ξ_1, ξ_2, −ξ_2, ...
        self.draws[k] = xi
        return np.array([self._natural(k, j)[0] for j in range(len(xi))])

    def _natural(self, k, j) -> tuple[np.ndarray, np.ndarray]:
        """(w̃_j, g_j) of trial k's draw j from θ and ξ_j: w̃_j = Cᵀξ_j + w, g_j = (w̃_j − w, eq. (5)).
        One draw at a time, so that the state holds the P draws' ξ (P n numbers), not their g (P n(n + 3)/2)."""
        n = self.n_params
        w, chol = self.params[k, :n], self.params[k, None, n:]
        natural = np.empty(self.params.shape[1])
        c_xi, _ = natural_cholesky_gradient(self.draws[k, j, None], chol, out=natural[None, n:])
        w_tilde = c_xi[0] + w
        np.subtract(w_tilde, w, out=natural[:n])
        return w_tilde, natural

    def _update(self, k, fitness):
        h, n = self.hparams, self.n_params
        baseline = self.baseline[k] if np.isfinite(self.baseline[k]) else fitness.mean()
        advantages, kept = fitness - baseline, {}
        if h["normalise_advantages"]:
            mean_square = float(np.mean(advantages ** 2))
            square = (self.square[k] + h["baseline_rate"] * (mean_square - self.square[k])
                      if np.isfinite(self.square[k]) else mean_square)  # v ← v + ρ (mean_j (F_j − b)² − v)
            advantages = advantages / np.sqrt(square) if square > 0 else np.zeros_like(advantages)
            kept["square"] = np.array(square)
        step = np.zeros(self.params.shape[1])
        for j, advantage in enumerate(advantages):  # Σ_j A_j g_j, summed j = 1, 2, ...
            step += advantage * self._natural(k, j)[1]
        step /= len(fitness)
        step[:n] *= h["alpha"]
        step[n:] *= h["alpha"] * h["exploration_step"]
        params = self._floor_exploration((self.params[k] + step)[None])[0]  # diag C ≥ min_std
        return {"params": params, "baseline": np.array(baseline + h["baseline_rate"] * (fitness.mean() - baseline)),
                **kept}

    def _diagonal_of_factor(self) -> np.ndarray:
        return self.n_params + diagonal_positions(self.n_params)

    def _mean(self, k):
        return self.params[k, :self.n_params].copy()

    def _theta(self, k):
        return self.params[k].copy()

    def _scale_of(self, theta):
        return CholeskyGaussian.from_theta(theta, self.n_params).std


register_learner("npg-w", NPGW, aliases=("npgpe",))
register_learner("npg-w-diag", NPGWDiagonal)
register_learner("npg-w-bounded", NPGWBounded)
# both with the advantages normalised (α free of the return's scale); a run stored before that option ran raw
register_learner("npg-w-episodic", NPGWEpisodic, defaults={"normalise_advantages": 1})
# the same with antithetic pairs and NES's population (docs/SUITE.md, "Why NPG(w) does not learn Swimmer")
register_learner("npg-w-episodic-sym", NPGWEpisodic, defaults={"symmetric": 1, "samples": 0, "normalise_advantages": 1})
register_learner("npg-w-lowrank", NPGWLowRank)
register_learner("vpg-w", VPGW)
