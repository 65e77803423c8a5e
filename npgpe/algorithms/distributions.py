"""Exploration distributions μ(w̃|θ) over controller parameters (section 3 of the paper).

``CholeskyGaussian``: μ(w̃|θ) = N(w, CᵀC), C upper triangular, θ = ⟨w, C⟩ of dimension n(n+3)/2,
flattened as [w, C_{1,1:n}, C_{2,2:n}, ..., C_{n,n}] (the upper-triangular entries row by row).
Its natural eligibility F_θ⁻¹∇_θ log μ is eq. (5), computed in O(n²) (ξξᵀ has rank one) without forming F_θ.

``DiagonalGaussian``: μ(w̃|θ) = Π_i N(w_i, σ_i²), θ = ⟨w, σ⟩ of dimension 2n; the O(n) variant
that the end of section 3.3 mentions.

Every array may carry leading batch axes (the trial axis K): mean (..., n), chol (..., n, n),
std (..., n). Small matrix products and triangular solves are written as explicit loops over the
n-long contraction index, so that a trial's numbers never depend on how many trials share the
call (a BLAS matmul may sum in a batch-size-dependent order).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from npgpe.algorithms import compiled

LOG_2PI = float(np.log(2.0 * np.pi))


# ----------------------------------------------------------------------------- small batched algebra

def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b over the last two axes, summed in the fixed order k = 0, 1, ..."""
    out = a[..., :, 0, None] * b[..., None, 0, :]
    for k in range(1, a.shape[-1]):
        out = out + a[..., :, k, None] * b[..., None, k, :]
    return out


def _solve_lower_transposed(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """ξ with Cᵀξ = rhs, C upper triangular (forward substitution)."""
    n = chol.shape[-1]
    xi = np.zeros(np.broadcast_shapes(rhs.shape, chol.shape[:-1]))
    for i in range(n):
        acc = rhs[..., i]
        for j in range(i):
            acc = acc - chol[..., j, i] * xi[..., j]
        xi[..., i] = acc / chol[..., i, i]
    return xi


def _solve_upper(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """η with Cη = rhs, C upper triangular (back substitution)."""
    n = chol.shape[-1]
    eta = np.zeros(np.broadcast_shapes(rhs.shape, chol.shape[:-1]))
    for i in reversed(range(n)):
        acc = rhs[..., i]
        for j in range(i + 1, n):
            acc = acc - chol[..., i, j] * eta[..., j]
        eta[..., i] = acc / chol[..., i, i]
    return eta


@lru_cache(maxsize=None)
def upper_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the upper-triangular entries of an n × n matrix, row by row."""
    rows, cols = np.triu_indices(n)
    rows.flags.writeable = False
    cols.flags.writeable = False
    return rows, cols


@lru_cache(maxsize=None)
def _upper_mask(n: int) -> np.ndarray:
    mask = np.triu(np.ones((n, n)))
    mask.flags.writeable = False
    return mask


@lru_cache(maxsize=None)
def identity(n: int) -> np.ndarray:
    eye = np.eye(n)
    eye.flags.writeable = False
    return eye


def _diagonal(a: np.ndarray) -> np.ndarray:
    return np.diagonal(a, axis1=-2, axis2=-1)


def _standard_normal(rng, shape: tuple[int, ...]) -> np.ndarray:
    """ξ ~ N(0, I) of ``shape``: from one Generator, or row k from the k-th of a sequence of Generators."""
    if isinstance(rng, np.random.Generator):
        return rng.standard_normal(shape)
    if isinstance(rng, Sequence) and all(isinstance(g, np.random.Generator) for g in rng):
        if len(shape) < 2 or shape[0] != len(rng):
            raise ValueError(f"{len(rng)} generators need a batch of shape ({len(rng)}, n), got {shape}")
        xi = np.empty(shape)
        for row, g in zip(xi, rng):
            g.standard_normal(out=row)  # the same draws as g.standard_normal(shape[1:])
        return xi
    raise ValueError(f"rng must be a numpy Generator or a sequence of them, got {type(rng).__name__}")


# ----------------------------------------------------------------------------- θ flattening

def theta_dim(n: int) -> int:
    """d = n(n+3)/2, the dimension of θ = ⟨w, C⟩."""
    return n * (n + 3) // 2


def flatten_cholesky(mean: np.ndarray, chol: np.ndarray) -> np.ndarray:
    """θ = [w, upper-triangular entries of C row by row], shape (..., n(n+3)/2); also flattens gradients."""
    n = mean.shape[-1]
    rows, cols = upper_indices(n)
    return np.concatenate([mean, chol[..., rows, cols]], axis=-1)


def unflatten_cholesky(theta: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(w, C) from θ laid out by ``flatten_cholesky``."""
    theta = np.asarray(theta, dtype=float)
    if theta.shape[-1] != theta_dim(n):
        raise ValueError(f"θ of n = {n} needs {theta_dim(n)} entries, got {theta.shape[-1]}")
    rows, cols = upper_indices(n)
    chol = np.zeros(theta.shape[:-1] + (n, n))
    chol[..., rows, cols] = theta[..., n:]
    return theta[..., :n].copy(), chol


def flatten_diagonal(mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """θ = [w, σ], shape (..., 2n)."""
    return np.concatenate([mean, std], axis=-1)


def unflatten_diagonal(theta: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    theta = np.asarray(theta, dtype=float)
    if theta.shape[-1] != 2 * n:
        raise ValueError(f"θ of n = {n} needs {2 * n} entries, got {theta.shape[-1]}")
    return theta[..., :n].copy(), theta[..., n:].copy()


# ----------------------------------------------------------------------------- eq. (5)

@lru_cache(maxsize=None)
def row_starts(n: int) -> np.ndarray:
    """Where row i of C's upper triangle starts in its row-by-row packing (``upper_indices``): i·n − i(i−1)/2."""
    i = np.arange(n + 1)
    starts = i * n - i * (i - 1) // 2
    starts.flags.writeable = False
    return starts


class _RunningSums:
    """The workspace of eq. (5) for ξ of shape (K, n): a buffer of C's packed shape and, for each row i
    from the second last up, the views (T_i right of the diagonal, T_{i+1}) that one addition joins."""

    def __init__(self, shape: tuple[int, ...]):
        n = shape[-1]
        starts = row_starts(n)
        self.counts = n - np.arange(n)  # entries of row i
        self.tail = np.empty(shape[:-1] + (int(starts[-1]),))
        self.pairs = [(self.tail[..., starts[i] + 1:starts[i + 1]],
                       self.tail[..., starts[i + 1]:2 * starts[i + 1] - starts[i] - 1]) for i in range(n - 2, -1, -1)]


@lru_cache(maxsize=8)
def _running_sums(shape: tuple[int, ...]) -> _RunningSums:
    return _RunningSums(shape)


def natural_cholesky_gradient(xi: np.ndarray, packed: np.ndarray, out: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
    """(Cᵀξ, F_θ⁻¹∇_C log μ) for ξ (..., n) and C's upper triangle packed row by row (..., n(n+1)/2),
    the layout of θ's C part; the gradient comes packed the same way (into ``out`` when given). Eq. (5),
    the one implementation.

    eq. (5): F⁻¹∇_C log μ = (triu(ξξᵀ) − ½diag(ξξᵀ) − ½I) C. ξξᵀ has rank one, so the product
    costs O(n²): row i of triu(ξξᵀ) C is ξ_i T_i with T_i = Σ_{j≥i} ξ_j C_j, a reverse running sum
    of C's rows, and T_0 = Cᵀξ is Algorithm 1's draw. T_i is zero left of column i, so it is kept
    packed like C: the sum runs row by row from the last (one vector addition per row, in a fixed
    order, so a trial's numbers do not depend on how many trials share the call), and nothing of
    size n × n is formed. From ``compiled.COMPILED_FROM`` parameters on, where numba is installed, a
    compiled kernel does the same arithmetic in the same order in one pass (the same numbers).
    """
    n = xi.shape[-1]
    shape = (len(xi), n * (n + 1) // 2) if xi.ndim == 2 else None
    if (n >= compiled.COMPILED_FROM and compiled.available() and packed.shape == shape
            and xi.dtype == packed.dtype == float and (out is None or out.shape == shape)):
        out = np.empty_like(packed) if out is None else out
        if packed.strides[-1] == out.strides[-1] == packed.itemsize:  # rows contiguous (θ's C part is)
            c_xi, running = np.empty_like(xi), np.empty(n)
            for k in range(len(xi)):  # the same numbers in one pass, trial by trial
                compiled.natural_cholesky_gradient_row(xi[k], packed[k], c_xi[k], out[k], running)
            return c_xi, out
    sums = _running_sums(xi.shape)
    xi_at = np.repeat(xi, sums.counts, axis=-1)  # ξ_i at each entry (i, j) of row i
    tail = np.multiply(xi_at, packed, out=sums.tail)  # ξ_i C_ij, then T_i's entries in place
    for right, below in sums.pairs:  # T_i = ξ_i C_i + T_{i+1} right of the diagonal; T_ii = ξ_i C_ii
        np.add(right, below, out=right)
    c_xi = tail[..., :n].copy()  # T_0 = Cᵀξ
    # eq. (5), row i: ξ_i T_i − ½(ξ_i² + 1) C_i
    decay = np.repeat(0.5 * (xi * xi + 1.0), sums.counts, axis=-1)
    np.multiply(decay, packed, out=decay)
    np.multiply(xi_at, tail, out=xi_at)
    return c_xi, np.subtract(xi_at, decay, out=out if out is not None else xi_at)


def vanilla_cholesky_gradient(xi: np.ndarray, packed: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Cᵀξ, ∇_w log μ, ∇_C log μ packed like C) for ξ (..., n) and C's upper triangle packed row by
    row (..., n(n+1)/2): VPG(w)'s draw and eligibility on θ's layout, in O(n²) without an n × n array.

        Cᵀξ         column j: Σ_{k ≤ j} ξ_k C_kj, summed k = 0, 1, ...: a forward running sum of C's
                    rows, row i adding row i − 1 right of its diagonal
        ∇_w log μ   η = C⁻¹ξ = Σ̃⁻¹(w̃ − w), back substitution η_i = (ξ_i − Σ_{j>i} C_ij η_j) / C_ii
        ∇_C log μ   triu(ξηᵀ) − diag(1/C_ii)          (``CholeskyGaussian.grad_log_prob``, section 3.3)

    The sums run in the order of ``CholeskyGaussian``'s dense loops (x − y is x + (−y) exactly), so
    the numbers are its numbers, and a trial's do not depend on how many trials share the call.
    """
    n = xi.shape[-1]
    starts = row_starts(n)
    counts = n - np.arange(n)
    running = np.repeat(xi, counts, axis=-1) * packed  # ξ_i C_ij at entry (i, j)
    for i in range(1, n):  # row i += row i − 1 right of its diagonal: Σ_{k ≤ i} ξ_k C_kj for j ≥ i
        row = running[..., starts[i]:starts[i + 1]]
        np.add(running[..., starts[i - 1] + 1:starts[i]], row, out=row)
    c_xi = running[..., starts[:-1]]  # the diagonal entry of row j holds column j's whole sum
    eta = np.zeros_like(xi)
    for i in range(n - 1, -1, -1):
        terms = np.empty(xi.shape[:-1] + (n - i,))
        terms[..., 0] = xi[..., i]
        np.multiply(packed[..., starts[i] + 1:starts[i + 1]], eta[..., i + 1:], out=terms[..., 1:])
        np.negative(terms[..., 1:], out=terms[..., 1:])
        eta[..., i] = np.add.accumulate(terms, axis=-1)[..., -1] / packed[..., starts[i]]
    grad = np.repeat(xi, counts, axis=-1) * eta[..., upper_indices(n)[1]]  # ξ_i η_j at entry (i, j)
    grad[..., starts[:-1]] -= 1.0 / packed[..., starts[:-1]]
    return c_xi, eta, grad


# ----------------------------------------------------------------------------- distributions

def gaussian_kl(mean0, chol0, mean1, chol1) -> np.ndarray:
    """KL(N(m₀, C₀ᵀC₀) ‖ N(m₁, C₁ᵀC₁)) for upper-triangular C, over leading batch axes:

        ½ [‖C₀C₁⁻¹‖²_F + ‖C₁⁻ᵀ(m₁ − m₀)‖² − n] + Σ_i (log|c₁,ii| − log|c₀,ii|)

    (tr Σ₁⁻¹Σ₀ = ‖C₀C₁⁻¹‖²_F, log det Σ = 2 Σ_i log|c_ii|). The size of a policy update: μ(w̃|θ) before
    and after for NPG(w), π_U(u|s, θ) at one state for the control-based learners.
    """
    mean0, chol0, mean1, chol1 = (np.asarray(a, dtype=float) for a in (mean0, chol0, mean1, chol1))
    n = mean0.shape[-1]
    ratio = _solve_lower_transposed(chol1[..., None, :, :], chol0)  # rows of C₀C₁⁻¹: C₁ᵀ x_i = (row i of C₀)
    whitened = _solve_lower_transposed(chol1, mean1 - mean0)
    log_det = np.log(np.abs(_diagonal(chol1))) - np.log(np.abs(_diagonal(chol0)))
    return 0.5 * ((ratio * ratio).sum(axis=(-2, -1)) + (whitened * whitened).sum(axis=-1) - n) + log_det.sum(axis=-1)


class CholeskyGaussian:
    """μ(w̃|θ) = N(w, CᵀC) with C upper triangular and a non-zero diagonal."""

    def __init__(self, mean, chol):
        self.mean = np.asarray(mean, dtype=float)
        self.chol = np.asarray(chol, dtype=float)
        n = self.mean.shape[-1]
        if self.chol.shape[-2:] != (n, n) or self.chol.shape[:-2] != self.mean.shape[:-1]:
            raise ValueError(f"chol must have shape {self.mean.shape[:-1] + (n, n)}, got {self.chol.shape}")
        if np.any(self.chol * (1.0 - _upper_mask(n)) != 0.0):
            raise ValueError("chol must be upper triangular")
        self.n = n

    @classmethod
    def from_parts(cls, mean: np.ndarray, chol: np.ndarray) -> "CholeskyGaussian":
        """μ of float arrays (..., n) and (..., n, n) whose C is upper triangular by construction (not re-checked)."""
        distribution = cls.__new__(cls)
        distribution.mean, distribution.chol, distribution.n = mean, chol, mean.shape[-1]
        return distribution

    @classmethod
    def from_theta(cls, theta, n: int) -> "CholeskyGaussian":
        """μ of θ laid out by ``flatten_cholesky``: C is upper triangular by construction, so it is not re-checked."""
        return cls.from_parts(*unflatten_cholesky(theta, n))

    def to_theta(self) -> np.ndarray:
        return flatten_cholesky(self.mean, self.chol)

    @property
    def cov(self) -> np.ndarray:
        """Σ̃ = CᵀC."""
        return _matmul(np.swapaxes(self.chol, -1, -2), self.chol)

    @property
    def std(self) -> np.ndarray:
        """√diag Σ̃, the marginal standard deviations: the column norms of C."""
        return np.sqrt(np.cumsum(self.chol * self.chol, axis=-2)[..., -1, :])

    def sample(self, rng) -> tuple[np.ndarray, np.ndarray]:
        """(w̃, ξ) with w̃ = Cᵀξ + w, ξ ~ N(0, I) (Algorithm 1, line 3)."""
        xi = _standard_normal(rng, self.mean.shape)
        # Cᵀξ = Σ_j ξ_j C_j (C_j: row j of C), summed in the order j = 0, 1, ...
        return np.cumsum(xi[..., :, None] * self.chol, axis=-2)[..., -1, :] + self.mean, xi

    def whiten(self, w_tilde) -> np.ndarray:
        """ξ = C⁻ᵀ(w̃ − w)."""
        return _solve_lower_transposed(self.chol, np.asarray(w_tilde, dtype=float) - self.mean)

    def log_prob(self, w_tilde) -> np.ndarray:
        """log μ(w̃|θ) = −½n log 2π − Σ_i log|c_ii| − ½|ξ|²."""
        xi = self.whiten(w_tilde)
        return (-0.5 * self.n * LOG_2PI - np.log(np.abs(_diagonal(self.chol))).sum(axis=-1)
                - 0.5 * (xi * xi).sum(axis=-1))

    def grad_log_prob(self, w_tilde, xi=None) -> tuple[np.ndarray, np.ndarray]:
        """Vanilla ∇_θ log μ: (Σ̃⁻¹(w̃ − w), triu(Y C⁻ᵀ) − diag(C⁻¹)), Y = ξξᵀ (section 3.3).

        ξ = C⁻ᵀ(w̃ − w) unless given (the ξ that ``sample`` drew).
        """
        if xi is None:
            xi = self.whiten(w_tilde)
        inv_chol_xi = _solve_upper(self.chol, xi)
        grad_mean = inv_chol_xi
        grad_chol = _upper_mask(self.n) * (xi[..., :, None] * inv_chol_xi[..., None, :])
        grad_chol = grad_chol - identity(self.n) / _diagonal(self.chol)[..., None, :]
        return grad_mean, grad_chol

    def natural_grad_log_prob(self, w_tilde, xi=None) -> tuple[np.ndarray, np.ndarray]:
        """F_θ⁻¹∇_θ log μ: (w̃ − w, (triu(Y) − ½diag(Y) − ½I) C), Y = ξξᵀ; ξ = C⁻ᵀ(w̃ − w) unless given."""
        w_tilde = np.asarray(w_tilde, dtype=float)
        if xi is None:
            xi = self.whiten(w_tilde)
        rows, cols = upper_indices(self.n)
        packed = natural_cholesky_gradient(xi, np.ascontiguousarray(self.chol[..., rows, cols]))[1]
        natural_chol = np.zeros_like(self.chol)
        natural_chol[..., rows, cols] = packed  # zero below the diagonal, as C
        return w_tilde - self.mean, natural_chol


class DiagonalGaussian:
    """μ(w̃|θ) = Π_i N(w_i, σ_i²) with σ_i ≠ 0; F_θ is diagonal, so F⁻¹∇log μ costs O(n)."""

    def __init__(self, mean, std):
        self.mean = np.asarray(mean, dtype=float)
        self.std_params = np.asarray(std, dtype=float)
        if self.std_params.shape != self.mean.shape:
            raise ValueError(f"std must have the shape of mean {self.mean.shape}, got {self.std_params.shape}")
        self.n = self.mean.shape[-1]

    @classmethod
    def from_theta(cls, theta, n: int) -> "DiagonalGaussian":
        return cls(*unflatten_diagonal(theta, n))

    def to_theta(self) -> np.ndarray:
        return flatten_diagonal(self.mean, self.std_params)

    @property
    def cov(self) -> np.ndarray:
        """diag(σ²)."""
        return self.std_params[..., :, None] ** 2 * identity(self.n)

    @property
    def std(self) -> np.ndarray:
        return np.abs(self.std_params)

    def sample(self, rng) -> tuple[np.ndarray, np.ndarray]:
        """(w̃, ξ) with w̃ = σ ⊙ ξ + w, ξ ~ N(0, I)."""
        xi = _standard_normal(rng, self.mean.shape)
        return self.std_params * xi + self.mean, xi

    def whiten(self, w_tilde) -> np.ndarray:
        return (np.asarray(w_tilde, dtype=float) - self.mean) / self.std_params

    def log_prob(self, w_tilde) -> np.ndarray:
        xi = self.whiten(w_tilde)
        return -0.5 * self.n * LOG_2PI - np.log(self.std).sum(axis=-1) - 0.5 * (xi * xi).sum(axis=-1)

    def grad_log_prob(self, w_tilde, xi=None) -> tuple[np.ndarray, np.ndarray]:
        """Vanilla ∇_θ log μ: ((w̃ − w)/σ², (ξ² − 1)/σ), ξ = (w̃ − w)/σ unless given."""
        if xi is None:
            xi = self.whiten(w_tilde)
        return xi / self.std_params, (xi * xi - 1.0) / self.std_params

    def natural_grad_log_prob(self, w_tilde, xi=None) -> tuple[np.ndarray, np.ndarray]:
        """F_θ⁻¹∇_θ log μ with F_θ = diag(1/σ², 2/σ²): (w̃ − w, ½(ξ² − 1)σ), eq. (5) for diagonal C."""
        w_tilde = np.asarray(w_tilde, dtype=float)
        if xi is None:
            xi = self.whiten(w_tilde)
        return w_tilde - self.mean, 0.5 * (xi * xi - 1.0) * self.std_params
