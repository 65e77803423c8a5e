"""NAC(u): Natural Actor-Critic (Peters & Schaal, Neurocomputing 2008) with an LSTD-Q(λ) critic,
on the same control-based exploration as NPG(u) (the paper's third comparison learner)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from npgpe.algorithms.base import DivergedError, Hparams, LearnerBase, choice, number, ordered_dot
from npgpe.algorithms.control_based import ControlExploration
from npgpe.algorithms.distributions import upper_indices
from npgpe.algorithms.registry import register_learner


@dataclass
class NACHparams(Hparams):
    """Hyper-parameters of NAC(u) with LSTD-Q(λ)."""

    alpha: float = number(0.1, 0.0, low_open=True, doc="α, step size of the actor")
    discount: float = number(0.9, 0.0, 1.0, high_open=True, doc="γ of the critic; = β so that its optimum is w*(β)")
    lstd_lambda: float = number(0.0, 0.0, 1.0, doc="λ of LSTD-Q(λ)")
    forgetting: float = number(0.5, 0.0, 1.0, doc="statistics ×= this after each actor update")
    angle_tolerance_deg: float = number(5.0, 0.0, 180.0, low_open=True,
                                        doc="update when successive estimates differ by less than this")
    check_interval: int = number(20, 1, integer=True, doc="steps between successive estimates that are compared")
    max_steps_between_updates: int = number(500, 1, integer=True)
    critic_ridge: float = number(1e-6, 0.0, low_open=True, doc="added to the LSTD matrix before solving")
    state_basis: str = choice("quadratic", "linear", doc='φ(s): "quadratic" [s_i s_j (i ≤ j), 1] or "linear" [s, 1]')
    baseline_rate: float = number(0.01, 0.0, 1.0, low_open=True, doc="running average reward, reported only")
    init_mean: float = number(0.0)
    init_std: float = number(0.5, 0.0, low_open=True)
    min_std: float = number(1e-3, 0.0, low_open=True)


class NACU(ControlExploration, LearnerBase):
    """NAC(u): Natural Actor-Critic (Peters & Schaal, Neurocomputing 2008) with LSTD-Q(λ).

    Critic on φ̂_t = [φ(s_t), ∇log π(u_t|s_t)] and φ̃_t = [φ(s_{t+1}), 0]:
        z ← λz + φ̂_t,  A ← A + z(φ̂_t − γφ̃_t)ᵀ,  b ← b + z r_t,  [v, g̃] = (A + εI)⁻¹ b.
    The compatible part g̃ is the natural gradient. Every ``check_interval`` steps g̃ is compared
    with the previous estimate; when their angle is below ``angle_tolerance_deg`` (or after
    ``max_steps_between_updates`` steps) θ ← θ + α g̃ and A, b, z are multiplied by ``forgetting``.
    State basis φ(s): LQR "quadratic" [s², 1] (V is quadratic in s); crawler "linear" s = [o₁, o₂, 1]
    (the constant is already in s). The transition t is processed in the ``act`` that receives
    s_{t+1}; ``learn`` stores r_t (and updates the reported running-average reward).
    """

    name = "nac-u"
    Hparams = NACHparams
    _DRAW, _FEEDBACK = "act", "learn"
    _STATE = LearnerBase._STATE + ("pending_features", "pending_reward", "has_pending", "has_reward",
                               "critic_trace", "critic_matrix", "critic_vector", "reference",
                               "has_reference", "steps_since_update", "episode_ended")

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        self.baseline = np.zeros(self.n_trials)
        K, d = self.theta.shape
        p = self._state_features(np.zeros((1, controller.n_state))).shape[1] + d
        self.n_state_features = p - d
        self.pending_features = np.zeros((K, p))
        self.pending_reward = np.zeros(K)
        self.has_pending = np.array(False)
        self.has_reward = np.array(False)
        self.critic_trace = np.zeros((K, p))
        self.critic_matrix = np.zeros((K, p, p))
        self.critic_vector = np.zeros((K, p))
        self.reference = np.zeros((K, d))
        self.has_reference = np.zeros(K, dtype=bool)
        self.steps_since_update = np.zeros(K, dtype=np.int64)
        self.episode_ended = np.zeros(K, dtype=bool)  # the pending transition is an episode's last

    def _state_features(self, s: np.ndarray) -> np.ndarray:
        if self.hparams["state_basis"] == "quadratic":
            rows, cols = upper_indices(s.shape[1])
            return np.concatenate([s[:, rows] * s[:, cols], np.ones((s.shape[0], 1))], axis=1)
        if getattr(self.controller, "constant_input", False):
            return s.copy()
        return np.concatenate([s, np.ones((s.shape[0], 1))], axis=1)

    def act(self, s) -> np.ndarray:
        s = self._check_state(s)
        state_features = self._state_features(s)
        if self.has_pending and self.has_reward:
            self._critic_and_actor(state_features)
        u, eligibility = self._sample(s)
        self.pending_features = np.concatenate([state_features, eligibility], axis=1)
        self.has_pending = np.array(True)
        self.has_reward = np.array(False)
        return u

    def learn(self, r) -> None:
        r = self._check_reward(r)
        if not self.has_pending or self.has_reward:
            raise ValueError(f"{self.name}: learn() needs a preceding act()")
        if not np.all(np.isfinite(r)):
            trial = int(np.flatnonzero(~np.isfinite(r))[0])
            raise DivergedError(f"{self.name}: reward of trial {trial} is not finite at step {int(self.steps[trial]) + 1}", trial)
        _, self.baseline = self._updated_baseline(r)
        self.pending_reward = r.copy()
        self.has_reward = np.array(True)
        self.steps = self.steps + 1

    def end_episodes(self, ended: np.ndarray) -> None:
        """The pending transition of these trials is their episode's last: it is not bootstrapped
        (φ̃ = 0: no value after a fall; after a time limit the last state is not observed, the same) and
        the critic's trace z restarts after it."""
        self.episode_ended = self.episode_ended | ended

    def _critic_and_actor(self, next_state_features: np.ndarray) -> None:
        h = self.hparams
        K, d = self.theta.shape
        features = self.pending_features
        next_features = np.concatenate([next_state_features, np.zeros((K, d))], axis=1)
        ended = self.episode_ended
        if ended.any():
            next_features = np.where(ended[:, None], 0.0, next_features)
        # LSTD-Q(λ): z ← λz + φ̂, A ← A + z(φ̂ − γφ̃)ᵀ, b ← b + z r
        trace = h["lstd_lambda"] * self.critic_trace + features
        matrix = self.critic_matrix + trace[:, :, None] * (features - h["discount"] * next_features)[:, None, :]
        vector = self.critic_vector + trace * self.pending_reward[:, None]
        steps_since_update = self.steps_since_update + 1
        check = steps_since_update % h["check_interval"] == 0
        # [v, g̃] = (A + εI)⁻¹b, solved only for the trials that compare or update now (every check_interval
        # steps): each trial's solve is its own, so the others' rows, never read, are left 0
        solve = check | (steps_since_update >= h["max_steps_between_updates"])
        natural_gradient = np.zeros((K, d))
        if solve.any():
            rows = slice(None) if solve.all() else np.flatnonzero(solve)
            ridge = h["critic_ridge"] * np.eye(matrix.shape[1])
            natural_gradient[rows] = np.linalg.solve(matrix[rows] + ridge,
                                                     vector[rows][:, :, None])[:, self.n_state_features:, 0]
        norms = np.sqrt(ordered_dot(natural_gradient, natural_gradient) * ordered_dot(self.reference, self.reference))
        cosine = ordered_dot(natural_gradient, self.reference) / np.where(norms > 0, norms, 1.0)
        agree = check & self.has_reference & (norms > 0) & (cosine >= math.cos(math.radians(h["angle_tolerance_deg"])))
        update = agree | (steps_since_update >= h["max_steps_between_updates"])
        reference = np.where(check[:, None], natural_gradient, self.reference)
        has_reference = (self.has_reference | check) & ~update

        theta = self.theta + np.where(update[:, None], h["alpha"] * natural_gradient, 0.0)
        theta = self._floor_exploration(theta)
        forget = np.where(update, h["forgetting"], 1.0)
        self._raise_if_not_finite(theta=theta, critic=vector)
        self.theta = theta
        self.critic_trace = forget[:, None] * trace
        if ended.any():
            self.critic_trace = np.where(ended[:, None], 0.0, self.critic_trace)
            self.episode_ended = np.zeros_like(ended)
        self.critic_matrix = forget[:, None, None] * matrix
        self.critic_vector = forget[:, None] * vector
        self.reference = reference
        self.has_reference = has_reference
        self.steps_since_update = np.where(update, 0, steps_since_update)
        self.has_pending = np.array(False)


register_learner("nac-u", NACU)
