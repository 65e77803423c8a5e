"""Episodic direct-policy-search methods of the leaderboard (ARS, PGPE, SNES, xNES, FD), K trials per object.

Each is a ``Generational`` (``npgpe.algorithms.generational``: candidates held H steps or one
episode, then an update of the search distribution) that defines its proposal and its update.
Sources: docs/DESIGN.md ("Episodic methods").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from npgpe.algorithms.base import Hparams, number
from npgpe.algorithms.generational import (FixedSpread, Generational, MeanAndStd, horizon_field, init_mean_field,
                                          nes_population)
from npgpe.algorithms.registry import register_learner

#: The registered names of this module's methods.
NAMES = ("ars", "pgpe", "snes", "xnes", "fd")  # the learners registered here


# ----------------------------------------------------------------------------- hyper-parameters

@dataclass
class ARSHparams(Hparams):
    """ARS V1-t (Mania et al. 2018, Algorithm 1). Defaults: untuned placeholders."""

    horizon: int = horizon_field()
    step_size: float = number(0.02, 0.0, low_open=True, doc="α: step size")
    noise: float = number(0.1, 0.0, low_open=True, doc="ν: std of the exploration noise (fixed)")
    directions: int = number(4, 1, integer=True, doc="N: directions per generation (2N candidates)")
    top_directions: int = number(2, 0, integer=True, doc="b ≤ N: the best directions used in the step (V1-t); 0: b = N (V1)")
    init_mean: float = init_mean_field()
    shift: float = number(0.0, doc="ARS's survival-bonus shift: training fitness sums r_t − shift (reported returns never do)")


@dataclass
class PGPEHparams(Hparams):
    """PGPE with symmetric sampling and reward normalisation (Sehnke et al. 2010)."""

    horizon: int = horizon_field()
    pairs: int = number(2, 1, integer=True, doc="symmetric pairs (w ± ε) per generation; the update averages them")
    mean_rate: float = number(0.2, 0.0, low_open=True, doc="α_μ (Sehnke et al. 2010: 0.2)")
    std_rate: float = number(0.1, 0.0, doc="α_σ (Sehnke et al. 2010: 0.1)")
    baseline_rate: float = number(0.1, 0.0, 1.0, low_open=True, doc="b ← b + rate (r̄ − b), moving average of rewards")
    init_mean: float = init_mean_field()
    init_std: float = number(0.5, 0.0, low_open=True, doc="σ₀: every entry of the initial σ")
    min_std: float = number(1e-3, 0.0, low_open=True, doc="floor on σ")


@dataclass
class NESHparams(Hparams):
    """SNES / xNES: population and learning rates default to the papers' values."""

    horizon: int = horizon_field()
    population: int = number(0, 0, integer=True, doc="λ; 0: the papers' 4 + ⌊3 ln n⌋")
    mean_rate: float = number(1.0, 0.0, low_open=True, doc="η_μ (papers: 1)")
    std_rate: float = number(0.0, 0.0, doc="η_σ; 0: the paper's ((3 + ln n)/(5√n) SNES, 3(3 + ln n)/(5n√n) xNES)")
    init_mean: float = init_mean_field()
    init_std: float = number(0.5, 0.0, low_open=True, doc="σ₀")


@dataclass
class XNESHparams(NESHparams):
    shape_rate: float = number(0.0, 0.0, doc="η_B; 0: the paper's 3(3 + ln n)/(5n√n)")


@dataclass
class FDHparams(Hparams):
    """Finite-difference policy gradient (Peters & Schaal 2008, section 3.1). Defaults: untuned placeholders."""

    horizon: int = horizon_field()
    perturbations: int = number(0, 0, integer=True, doc="I ≥ n + 1 perturbations per gradient; 0: I = 2n + 1")
    perturbation_std: float = number(0.2, 0.0, low_open=True, doc="std of each entry of Δθ_i")
    step_size: float = number(0.01, 0.0, low_open=True, doc="α: θ ← θ + α g_FD (0.1 diverged on the LQR)")
    init_mean: float = init_mean_field()


def nes_utilities(population: int) -> np.ndarray:
    """Fitness shaping u_1 ≥ ... ≥ u_λ by rank (1 = best): u_k = max(0, ln(λ/2 + 1) − ln k) / Σ_j max(0, ln(λ/2 + 1) − ln j) − 1/λ
    (Wierstra et al. 2014, eq. (13); used unchanged by SNES and xNES)."""
    ranks = np.arange(1, population + 1)
    raw = np.maximum(0.0, math.log(population / 2.0 + 1.0) - np.log(ranks))
    return raw / raw.sum() - 1.0 / population


# ----------------------------------------------------------------------------- ARS

class ARS(FixedSpread, Generational):
    """Augmented Random Search V1-t (Mania, Guy & Recht 2018, Algorithm 1), parameter-based; V2-t where the
    loop normalises the states (the gymnasium tasks).

    Per generation: δ_1..δ_N ~ N(0, I); candidates w + νδ_i and w − νδ_i (fitness r₊,i, r₋,i); the
    b directions with the largest max(r₊,i, r₋,i) step
        w ← w + α / (b σ_R) Σ_{top b} (r₊,i − r₋,i) δ_i,    σ_R the std of the 2b rewards used.
    """

    name = "ars"
    scale_powers = {"noise": 1, "step_size": 1}  # Δθ = α/(b σ_R) Σ (r⁺ − r⁻) δ with δ ~ N(0, I)
    Hparams = ARSHparams
    _STATE = Generational._STATE + ("weights", "directions_drawn")

    def _population_size(self) -> int:
        N = self.hparams["directions"]
        b = self.hparams["top_directions"] or N
        if b > N:
            raise ValueError(f"{self.name}: hyper-parameter top_directions = {b} must not exceed directions = {N}")
        self.top = b
        return 2 * N

    def _start(self) -> None:
        self.weights = np.full((self.n_trials, self.n_params), self.hparams["init_mean"])
        self.directions_drawn = np.zeros((self.n_trials, self.hparams["directions"], self.n_params))

    def _propose(self, k):
        delta = self.rngs[k].standard_normal((self.hparams["directions"], self.n_params))
        self.directions_drawn[k] = delta
        nu = self.hparams["noise"]
        # candidates in pairs: 2i = w + νδ_i, 2i + 1 = w − νδ_i
        return np.stack([self.weights[k] + nu * delta, self.weights[k] - nu * delta], axis=1).reshape(-1, self.n_params)

    def _update(self, k, fitness):
        plus, minus = fitness[0::2], fitness[1::2]
        top = np.argsort(-np.maximum(plus, minus), kind="stable")[:self.top]
        used = np.concatenate([plus[top], minus[top]])
        sigma_r = used.std()
        delta = self.directions_drawn[k][top]
        if sigma_r == 0.0:
            return {"weights": self.weights[k]}
        # Algorithm 1, line 7 (V1-t): w ← w + α/(b σ_R) Σ (r₊ − r₋) δ
        step = ((plus[top] - minus[top])[:, None] * delta).sum(axis=0)
        return {"weights": self.weights[k] + self.hparams["step_size"] / (self.top * sigma_r) * step}

    _fixed_std = "noise"


# ----------------------------------------------------------------------------- PGPE

class PGPE(MeanAndStd, Generational):
    """PGPE with symmetric sampling and reward normalisation (Sehnke et al., Neural Networks 2010).

    w̃ ~ N(μ, diag σ²). Per pair i: ε_i ~ N(0, diag σ²), candidates μ + ε_i and μ − ε_i with fitness
    r₊, r₋; m the largest fitness seen so far, b a moving average of the fitness. Averaged over pairs:
        Δμ = α_μ ε (r₊ − r₋) / (2m − r₊ − r₋)
        Δσ = α_σ ((r₊ + r₋)/2 − b) / (m − b) · (ε² − σ²)/σ
    (the normalised symmetric-sampling updates; a zero denominator contributes no step). σ ≥ min_std.
    """

    name = "pgpe"
    scale_powers = {"init_std": 1}  # Δμ ∝ ε and Δσ ∝ (ε² − σ²)/σ scale with σ
    Hparams = PGPEHparams
    _STATE = Generational._STATE + ("mu", "sigma", "epsilon", "baseline", "best_fitness")

    def _population_size(self) -> int:
        return 2 * self.hparams["pairs"]

    def _start(self) -> None:
        K, n = self.n_trials, self.n_params
        self.mu = np.full((K, n), self.hparams["init_mean"])
        self.sigma = np.full((K, n), self.hparams["init_std"])
        self.epsilon = np.zeros((K, self.hparams["pairs"], n))
        self.baseline = np.full(K, np.nan)  # set to the first generation's mean fitness
        self.best_fitness = np.full(K, -np.inf)

    def _propose(self, k):
        epsilon = self.sigma[k] * self.rngs[k].standard_normal((self.hparams["pairs"], self.n_params))
        self.epsilon[k] = epsilon
        return np.stack([self.mu[k] + epsilon, self.mu[k] - epsilon], axis=1).reshape(-1, self.n_params)

    def _update(self, k, fitness):
        h = self.hparams
        plus, minus = fitness[0::2], fitness[1::2]
        epsilon, mu, sigma = self.epsilon[k], self.mu[k], self.sigma[k]
        best = max(self.best_fitness[k], fitness.max())
        baseline = self.baseline[k] if np.isfinite(self.baseline[k]) else fitness.mean()
        mean_denominator = 2.0 * best - plus - minus
        mean_factor = np.divide(plus - minus, mean_denominator, out=np.zeros_like(plus), where=mean_denominator > 0)
        std_factor = ((plus + minus) / 2.0 - baseline) / (best - baseline) if best > baseline else np.zeros_like(plus)
        # Sehnke et al. 2010, symmetric sampling with reward normalisation (averaged over the pairs)
        delta_mu = h["mean_rate"] * (mean_factor[:, None] * epsilon).mean(axis=0)
        delta_sigma = h["std_rate"] * (std_factor[:, None] * (epsilon ** 2 - sigma ** 2) / sigma).mean(axis=0)
        return {"mu": mu + delta_mu, "sigma": np.maximum(sigma + delta_sigma, h["min_std"]),
                "baseline": np.array(baseline + h["baseline_rate"] * (fitness.mean() - baseline)),
                "best_fitness": np.array(best)}



# ----------------------------------------------------------------------------- NES

class SNES(MeanAndStd, Generational):
    """Separable NES (Schaul, Glasmachers & Schmidhuber, GECCO 2011, Algorithm 2).

    s_j ~ N(0, I), w̃_j = μ + σ ⊙ s_j; utilities u by rank (``nes_utilities``);
        ∇_μ = Σ_j u_j s_j,  ∇_σ = Σ_j u_j (s_j² − 1)
        μ ← μ + η_μ σ ⊙ ∇_μ,  σ ← σ ⊙ exp(η_σ/2 ∇_σ),  η_σ = (3 + ln n)/(5√n).
    """

    name = "snes"
    scale_powers = {"init_std": 1}
    Hparams = NESHparams
    _STATE = Generational._STATE + ("mu", "sigma", "samples")

    def _population_size(self) -> int:
        self.utilities = nes_utilities(self._lambda())
        return len(self.utilities)

    def _lambda(self) -> int:
        return self._positive("population", self.hparams["population"], 2, "4 + ⌊3 ln n⌋") \
            if self.hparams["population"] else nes_population(self.n_params)

    def _default_std_rate(self) -> float:
        n = self.n_params
        return (3.0 + math.log(n)) / (5.0 * math.sqrt(n))

    def _start(self) -> None:
        K, n = self.n_trials, self.n_params
        self.std_rate = self.hparams["std_rate"] or self._default_std_rate()
        self.mu = np.full((K, n), self.hparams["init_mean"])
        self.sigma = np.full((K, n), self.hparams["init_std"])
        self.samples = np.zeros((K, self.population_size, n))

    def _propose(self, k):
        self.samples[k] = self.rngs[k].standard_normal((self.population_size, self.n_params))
        return self.mu[k] + self.sigma[k] * self.samples[k]

    def _shaped(self, fitness: np.ndarray) -> np.ndarray:
        """u_j: the utility of candidate j's rank (best first; ties in candidate order)."""
        utilities = np.empty(len(fitness))
        utilities[np.argsort(-fitness, kind="stable")] = self.utilities
        return utilities

    def _update(self, k, fitness):
        u, s = self._shaped(fitness), self.samples[k]
        grad_mu = u @ s
        grad_sigma = u @ (s * s - 1.0)
        return {"mu": self.mu[k] + self.hparams["mean_rate"] * self.sigma[k] * grad_mu,
                "sigma": self.sigma[k] * np.exp(0.5 * self.std_rate * grad_sigma)}



class XNES(SNES):
    """Exponential NES (Glasmachers et al., GECCO 2010, Algorithm 1), A = σB with det B = 1.

    s_j ~ N(0, I), w̃_j = μ + σ B s_j; with the utilities u:
        G_δ = Σ u_j s_j,  G_M = Σ u_j (s_j s_jᵀ − I),  G_σ = tr(G_M)/n,  G_B = G_M − G_σ I
        μ ← μ + η_μ σ B G_δ,  σ ← σ exp(η_σ/2 G_σ),  B ← B expm(η_B/2 G_B),
    η_σ = η_B = 3(3 + ln n)/(5 n √n). expm of the symmetric G_B through its eigendecomposition.
    """

    name = "xnes"
    Hparams = XNESHparams
    _STATE = Generational._STATE + ("mu", "sigma", "shape", "samples")

    def _default_std_rate(self) -> float:
        n = self.n_params
        return 3.0 * (3.0 + math.log(n)) / (5.0 * n * math.sqrt(n))

    def _start(self) -> None:
        K, n = self.n_trials, self.n_params
        self.std_rate = self.hparams["std_rate"] or self._default_std_rate()
        self.shape_rate = self.hparams["shape_rate"] or self._default_std_rate()
        self.mu = np.full((K, n), self.hparams["init_mean"])
        self.sigma = np.full(K, self.hparams["init_std"])
        self.shape = np.tile(np.eye(n), (K, 1, 1))
        self.samples = np.zeros((K, self.population_size, n))

    def _propose(self, k):
        self.samples[k] = self.rngs[k].standard_normal((self.population_size, self.n_params))
        return self.mu[k] + self.sigma[k] * self.samples[k] @ self.shape[k].T

    def _update(self, k, fitness):
        u, s, n = self._shaped(fitness), self.samples[k], self.n_params
        grad_delta = u @ s
        grad_m = (u[:, None, None] * (s[:, :, None] * s[:, None, :])).sum(axis=0) - u.sum() * np.eye(n)
        grad_sigma = np.trace(grad_m) / n
        grad_b = grad_m - grad_sigma * np.eye(n)
        eigenvalues, eigenvectors = np.linalg.eigh(0.5 * self.shape_rate * grad_b)
        expm = (eigenvectors * np.exp(eigenvalues)) @ eigenvectors.T
        return {"mu": self.mu[k] + self.hparams["mean_rate"] * self.sigma[k] * self.shape[k] @ grad_delta,
                "sigma": np.array(self.sigma[k] * math.exp(0.5 * self.std_rate * grad_sigma)),
                "shape": self.shape[k] @ expm}

    def _scale_of(self, theta):
        n = self.n_params
        shape = theta[..., n + 1:].reshape(theta.shape[:-1] + (n, n))
        return theta[..., n, None] * np.sqrt((shape ** 2).sum(axis=-1))  # √diag σ²BBᵀ

    def _theta(self, k):
        return np.concatenate([self.mu[k], [self.sigma[k]], self.shape[k].ravel()])


# ----------------------------------------------------------------------------- finite differences

class FiniteDifference(FixedSpread, Generational):
    """Finite-difference policy gradient (Peters & Schaal 2008, section 3.1), parameter-based.

    Per generation I perturbations Δθ_i ~ N(0, σ_FD² I) and candidates θ + Δθ_i with fitness Ĵ_i;
    the gradient and the reference return come from the regression
        [g_FD; J_ref] = (ΔΘᵀΔΘ)⁻¹ ΔΘᵀ Ĵ,   ΔΘ = [Δθ_1 … Δθ_I; 1 … 1]ᵀ,
    solved by least squares, and θ ← θ + α g_FD.
    """

    name = "fd"
    scale_powers = {"perturbation_std": 1, "step_size": 2}  # g_FD ∝ 1/s
    Hparams = FDHparams
    _STATE = Generational._STATE + ("weights", "perturbations_drawn")

    def _population_size(self) -> int:
        n = self.n_params
        return self._positive("perturbations", self.hparams["perturbations"], n + 1, "2n + 1") \
            if self.hparams["perturbations"] else 2 * n + 1

    def _start(self) -> None:
        self.weights = np.full((self.n_trials, self.n_params), self.hparams["init_mean"])
        self.perturbations_drawn = np.zeros((self.n_trials, self.population_size, self.n_params))

    def _propose(self, k):
        delta = self.hparams["perturbation_std"] * self.rngs[k].standard_normal((self.population_size, self.n_params))
        self.perturbations_drawn[k] = delta
        return self.weights[k] + delta

    def _update(self, k, fitness):
        design = np.concatenate([self.perturbations_drawn[k], np.ones((self.population_size, 1))], axis=1)
        # Peters & Schaal 2008, eq. (11): [g_FD; J_ref] = (ΔΘᵀΔΘ)⁻¹ΔΘᵀĴ
        coefficients = np.linalg.lstsq(design, fitness, rcond=None)[0]
        return {"weights": self.weights[k] + self.hparams["step_size"] * coefficients[:-1]}

    _fixed_std = "perturbation_std"


for _name, _cls in zip(NAMES, (ARS, PGPE, SNES, XNES, FiniteDifference)):
    register_learner(_name, _cls)
