"""The diagonal-plus-low-rank Gaussian of ``npg-w-lowrank`` (beyond the paper): μ(w̃|θ) = N(w, D² + UUᵀ)
and its natural gradient, which has no closed form like eq. (5) and is solved by conjugate gradients.

Unlike ``distributions`` (the paper's Gaussians, with batch axes and loop-ordered sums), this class
holds one trial: the learner calls it trial by trial, so a trial's numbers are its own whatever K.
"""

from __future__ import annotations

import numpy as np


class LowRankGaussian:
    """μ(w̃|θ) = N(w, Σ), Σ = D² + UUᵀ with D = diag(d) and U of n × k (beyond the paper): O(n k) numbers,
    drawn as w̃ = w + d ⊙ ξ + Uη, (ξ, η) ~ N(0, I_{n+k}). One trial (vectors and matrices, no K axis).

    Σ⁻¹ by Woodbury: with P = D⁻², R = PU and M = I + UᵀPU (k × k),
        Σ⁻¹x = Px − Q(Uᵀ Px),  Q = Σ⁻¹U = R M⁻¹,  s = diag Σ⁻¹ = p − rowsum(R ⊙ Q).
    The score, δ = w̃ − w, S = Σ⁻¹δ, G = ∇_Σ log μ = ½(SSᵀ − Σ⁻¹):
        ∇_w = S,  ∇_d = 2d ⊙ diag G = d ⊙ (S² − s),  ∇_U = 2GU = S(SᵀU) − Q.
    The Fisher of w is Σ⁻¹, so its natural gradient is δ, as in eq. (5). The Fisher of (d, U) is
    F = JᵀMJ, J(x_d, X) = 2 diag(d ⊙ x_d) + XUᵀ + UXᵀ the change of Σ and M the metric ½ tr(Σ⁻¹AΣ⁻¹B):
        F(x_d, X) = (d ⊙ diag(Σ⁻¹AΣ⁻¹), Σ⁻¹AΣ⁻¹U),  A = J(x_d, X),
    O(n k²) per product. F is singular along N = {(0, UΩ): Ω skew} (U → UΩ leaves Σ as it is), and the
    score lies in N's orthogonal complement {UᵀX symmetric}; so F x = ∇ is solved there, by conjugate
    gradients from x = 0 preconditioned by Π B⁻¹ Π (``natural_gradient``): Π the orthogonal projection
    off N, B F's exact (k + 1) × (k + 1) block of each coordinate i (d_i and row i of U),
        [[2 d_i² s_i², 2 d_i s_i Q_i], [2 d_i s_i Q_iᵀ, Q_iᵀQ_i + s_i H]],  H = UᵀQ.
    F is B_P + L with B_P block-diagonal (the P = D⁻² terms of each block) and L of rank O(k²); B differs
    from B_P by L's block diagonal, so B⁻¹F is not I + low rank, but its spectrum does not spread with n:
    measured, about 8–16 products reach 10⁻⁹ for k = 2 from n = 10 to 5 916. Near-singular directions (a column
    of U nearly along an axis duplicates d: F's smallest eigenvalue there ~ε⁴ of its largest for a
    column ε off the axis) make the exact natural gradient outsized, which is why the learner damps.
    Where d sits at a small floor (p ≈ 10⁶), s and Fx subtract terms of order p²: relative errors of
    ~10⁻⁷ in their d-parts, below the damped solve's tolerance but not the undamped one's.
    """

    def __init__(self, mean, d, U):
        self.mean, self.d, self.U = (np.asarray(a, dtype=float) for a in (mean, d, U))
        self.p = 1.0 / (self.d * self.d)
        self.R = self.p[:, None] * self.U
        small = np.eye(self.U.shape[1]) + self.U.T @ self.R
        self.Q = np.linalg.solve(small, self.R.T).T  # R M⁻¹ (M symmetric)
        self.s = self.p - np.sum(self.R * self.Q, axis=1)
        self.H = self.U.T @ self.Q
        self._squares = self.p * (2.0 * self.s - self.p)  # for Σ_j a_j (Σ⁻¹_ij)² in ``fisher_times``
        self._gram = None  # UᵀU = VΛVᵀ for the projection off N, when first needed

    @property
    def cov(self) -> np.ndarray:
        return np.diag(self.d * self.d) + self.U @ self.U.T

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.d * self.d + np.sum(self.U * self.U, axis=1))

    def inverse_times(self, x: np.ndarray) -> np.ndarray:
        """Σ⁻¹x for x (n,) or (n, m), by Woodbury."""
        px = self.p[:, None] * x if x.ndim == 2 else self.p * x
        return px - self.Q @ (self.U.T @ px)

    def score(self, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(∇_w, ∇_d, ∇_U) log μ at w̃ = w + δ."""
        S = self.inverse_times(delta)
        return S, self.d * (S * S - self.s), np.outer(S, S @ self.U) - self.Q

    def fisher_times(self, x_d: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F(x_d, X) for the (d, U) block (the class docstring's formula)."""
        a = self.d * x_d
        AQ = 2.0 * a[:, None] * self.Q + X @ self.H + self.U @ (X.T @ self.Q)
        W = self.R.T @ (a[:, None] * self.R)
        # Σ_j a_j (Σ⁻¹_ij)² with Σ⁻¹ = P − RM⁻¹Rᵀ: p_i² a_i − 2 p_i a_i (p_i − s_i) + Q_i W Q_iᵀ
        squares = self._squares * a + np.einsum("ij,ij->i", self.Q @ W, self.Q)
        diagonal = squares + np.einsum("ij,ij->i", self.inverse_times(X), self.Q)
        return (2.0 * self.d) * diagonal, self.inverse_times(AQ)

    def off_null(self, X: np.ndarray) -> np.ndarray:
        """Π: X − UΩ with Ω skew such that Uᵀ(X − UΩ) is symmetric, i.e. (UᵀU)Ω + Ω(UᵀU) = UᵀX − XᵀU,
        solved in UᵀU's eigenbasis (Ω̃_ab = Ã_ab / (λ_a + λ_b); 0 where λ_a + λ_b vanishes, U of rank < k)."""
        if self.U.shape[1] < 2:
            return X
        if self._gram is None:
            self._gram = np.linalg.eigh(self.U.T @ self.U)
        lam, V = self._gram
        A = self.U.T @ X
        A = V.T @ (A - A.T) @ V
        pairs = lam[:, None] + lam[None, :]
        solvable = pairs > 1e-12 * max(float(lam[-1]), np.finfo(float).tiny)
        omega = np.divide(A, pairs, out=np.zeros_like(A), where=solvable)
        return X - self.U @ (V @ omega @ V.T)

    def _blocks(self) -> np.ndarray:
        """F's (k + 1) × (k + 1) block of each coordinate, (n, k+1, k+1) (the reference for ``_blocks_inverse``)."""
        n, k = self.U.shape
        blocks = np.empty((n, k + 1, k + 1))
        ds = self.d * self.s
        blocks[:, 0, 0] = 2.0 * ds * ds
        blocks[:, 0, 1:] = blocks[:, 1:, 0] = 2.0 * ds[:, None] * self.Q
        blocks[:, 1:, 1:] = self.Q[:, :, None] * self.Q[:, None, :] + self.s[:, None, None] * self.H
        return blocks

    def _blocks_inverse(self, ridge: float) -> np.ndarray:
        """(B_i + ρ_i I)⁻¹ for every coordinate i, (n, k+1, k+1), ρ_i = ridge + 10⁻⁸ tr B_i (which keeps a
        block invertible where k ≥ n makes it singular), in closed form with no per-block LAPACK call:
        B_i = [[a_i, b_iᵀ], [b_i, E_i]] with a_i = 2d_i²s_i², b_i = 2d_i s_i Q_i and E_i = s_i H + Q_iQ_iᵀ;
        with H = VΛVᵀ, (E_i + ρ_i I)⁻¹ = V (Δ_i + q_iq_iᵀ)⁻¹ Vᵀ, Δ_i = s_iΛ + ρ_i, q_i = VᵀQ_i, by
        Sherman–Morrison; then the block by its Schur complement σ_i = a_i + ρ_i − b_iᵀ(E_i + ρ_i I)⁻¹b_i.
        Where k ≥ n (blocks singular but for ρ, where the closed form cancels badly) numpy inverts them."""
        n, k = self.U.shape
        if k >= n:
            blocks = self._blocks()
            rho = ridge + 1e-8 * np.trace(blocks, axis1=1, axis2=2)
            return np.linalg.inv(blocks + rho[:, None, None] * np.eye(k + 1))
        lam, V = np.linalg.eigh(self.H)
        ds = self.d * self.s
        a = 2.0 * ds * ds
        trace = a + np.sum(self.Q * self.Q, axis=1) + self.s * float(np.sum(lam))
        rho = ridge + 1e-8 * trace
        q = self.Q @ V
        delta = self.s[:, None] * lam + rho[:, None]
        u = q / delta
        e_inv = np.einsum("ab,nb,cb->nac", V, 1.0 / delta, V)  # V Δ⁻¹ Vᵀ
        vu = u @ V.T
        e_inv -= (vu[:, :, None] * vu[:, None, :]) / (1.0 + np.sum(q * u, axis=1))[:, None, None]
        e_b = np.einsum("nab,nb->na", e_inv, 2.0 * ds[:, None] * self.Q)  # (E_i + ρ_i)⁻¹ b_i
        sigma = a + rho - np.sum(2.0 * ds[:, None] * self.Q * e_b, axis=1)
        inverse = np.empty((n, k + 1, k + 1))
        inverse[:, 0, 0] = 1.0 / sigma
        inverse[:, 0, 1:] = inverse[:, 1:, 0] = -e_b / sigma[:, None]
        inverse[:, 1:, 1:] = e_inv + e_b[:, :, None] * e_b[:, None, :] / sigma[:, None, None]
        return inverse

    def natural_gradient(self, delta: np.ndarray, iterations: int, damping: float = 0.0, tolerance: float = 1e-10
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(F + λ f̄ I)⁻¹(∇_d, ∇_U) log μ at w̃ = w + δ, f̄ the mean of F's diagonal and λ = ``damping``, by at
        most ``iterations`` steps of preconditioned conjugate gradients, stopping once the residual is below
        ``tolerance`` of the score. λ = 0 is the natural gradient."""
        n, k = self.U.shape
        _, g_d, g_U = self.score(delta)
        b = np.concatenate([g_d[:, None], g_U], axis=1)  # row i: (∇_{d_i}, ∇_{U_i}), the blocks' layout
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(self.d * self.d)) and np.all(np.isfinite(self.H))):
            # Σ overflowed (θ ran away; d² = inf makes p = 0 and the score a finite 0): say so, not a zero step
            return np.full(n, np.nan), np.full((n, k), np.nan)
        # f̄ = tr F / (n(k + 1)), tr F = Σ_i tr B_i = Σ_i (2d_i²s_i² + |Q_i|² + s_i tr H)
        ds = self.d * self.s
        trace = float(np.sum(2.0 * ds * ds) + np.sum(self.Q * self.Q) + np.sum(self.s) * np.trace(self.H))
        ridge = damping * trace / (n * (k + 1))  # λ f̄
        inverse = self._blocks_inverse(ridge)
        x = np.zeros_like(b)
        r = b.copy()
        project = not ridge  # F + λf̄I (λ > 0) is positive definite: no null space to keep off
        if project:
            r[:, 1:] = self.off_null(r[:, 1:])  # the score is off N; rounding is not

        def precondition(r):  # Π B⁻¹ Π r, r already off N
            z = np.einsum("nij,nj->ni", inverse, r)
            if project:
                z[:, 1:] = self.off_null(z[:, 1:])
            return z

        def dot(a, b):
            return float(np.add.reduce((a * b).ravel()))

        z = precondition(r)
        p = z.copy()
        rz = dot(r, z)
        stop = tolerance * np.sqrt(dot(b, b))
        for _ in range(iterations if rz > 0.0 else 0):
            fd, fU = self.fisher_times(p[:, 0], p[:, 1:])
            Fp = np.concatenate([fd[:, None], fU], axis=1)
            if ridge:
                Fp += ridge * p
            curvature = dot(p, Fp)
            if not curvature > 0.0:  # converged onto F's null space
                break
            step = rz / curvature
            x += step * p
            r -= step * Fp
            if np.sqrt(dot(r, r)) <= stop:
                break
            z = precondition(r)
            rz, previous = dot(r, z), rz
            if not rz > 0.0:
                break
            p = z + (rz / previous) * p
        return x[:, 0].copy(), x[:, 1:].copy()
