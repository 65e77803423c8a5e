"""NPG(w) with Σ = D² + UUᵀ (npg-w-lowrank): its score, Fisher and natural gradient against dense
computations that share nothing with the O(n k²) formulas (slogdet, finite differences, ½ tr(Σ⁻¹AΣ⁻¹B),
a pseudo-inverse), and the learner's draws against their covariance."""

import numpy as np
import pytest

from npgpe.algorithms import make_learner
from npgpe.algorithms.lowrank import LowRankGaussian
from npgpe.training import controller_for
import tasks


def _point(n, k, seed=0, scale=0.7):
    rng = np.random.default_rng(seed)
    return rng.normal(size=n), rng.uniform(0.3, 1.5, n), scale * rng.normal(size=(n, k)), rng


def _dense(n, k, d, U):
    """Σ(θ) for θ = (d, U) flat, its Jacobian by central differences (exact up to rounding: Σ is quadratic
    in θ), and the Fisher ½ tr(Σ⁻¹ ∂_aΣ Σ⁻¹ ∂_bΣ) with a dense inverse."""
    def sigma(v):
        dd, UU = v[:n], v[n:].reshape(n, k)
        return np.diag(dd ** 2) + UU @ UU.T

    theta, h = np.concatenate([d, U.ravel()]), 1e-5
    jac = [(sigma(theta + e) - sigma(theta - e)) / (2 * h) for e in np.eye(theta.size) * h]
    inv = np.linalg.inv(sigma(theta))
    fisher = np.array([[0.5 * np.trace(inv @ a @ inv @ b) for b in jac] for a in jac])
    return sigma, theta, np.array([a.ravel() for a in jac]).T, fisher


def _log_density(x, mean, cov):
    sign, logdet = np.linalg.slogdet(cov)
    r = x - mean
    return -0.5 * (logdet + r @ np.linalg.solve(cov, r) + len(x) * np.log(2 * np.pi))


@pytest.mark.parametrize("n, k", [(7, 3), (5, 1), (9, 2)])
def test_score_and_fisher_match_dense_computations(n, k):
    w, d, U, rng = _point(n, k, seed=n + k)
    mu = LowRankGaussian(w, d, U)
    sigma, theta, jac, fisher = _dense(n, k, d, U)
    assert np.allclose(mu.cov, sigma(theta)) and np.allclose(mu.std, np.sqrt(np.diag(sigma(theta))))
    w_tilde = w + rng.normal(size=n)
    h = 1e-6
    numeric = np.array([(_log_density(w_tilde, w, sigma(theta + e)) - _log_density(w_tilde, w, sigma(theta - e))) / (2 * h)
                        for e in np.eye(theta.size) * h])
    grad_w, grad_d, grad_U = mu.score(w_tilde - w)
    assert np.allclose(grad_w, np.linalg.solve(sigma(theta), w_tilde - w))
    assert np.allclose(np.concatenate([grad_d, grad_U.ravel()]), numeric, rtol=1e-6, atol=1e-7)
    x = rng.normal(size=theta.size)
    f_d, f_U = mu.fisher_times(x[:n], x[n:].reshape(n, k))
    assert np.allclose(np.concatenate([f_d, f_U.ravel()]), fisher @ x, rtol=1e-8, atol=1e-9)
    # the preconditioner's blocks: F's entries among d_i and row i of U (θ's order: d, then U row by row)
    for i in range(n):
        rows = [i, *(n + i * k + a for a in range(k))]
        assert np.allclose(mu._blocks()[i], fisher[np.ix_(rows, rows)], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("n, k, scale", [(7, 3, 0.7), (12, 2, 3.0), (6, 1, 0.1)])
def test_natural_gradient_moves_sigma_as_the_dense_pseudo_inverse(n, k, scale):
    """F is singular along U → UΩ, so the parameters of a natural gradient are not unique; the change of Σ
    it makes, J F⁺ ∇, is, and F x = ∇ must hold."""
    w, d, U, rng = _point(n, k, seed=10 * n + k, scale=scale)
    mu = LowRankGaussian(w, d, U)
    _, theta, jac, fisher = _dense(n, k, d, U)
    delta = d * rng.normal(size=n) + U @ rng.normal(size=k)
    _, g_d, g_U = mu.score(delta)
    g = np.concatenate([g_d, g_U.ravel()])
    x_d, x_U = mu.natural_gradient(delta, iterations=200)
    x = np.concatenate([x_d, x_U.ravel()])
    reference = jac @ (np.linalg.pinv(fisher, rcond=1e-10) @ g)
    assert np.allclose(jac @ x, reference, rtol=1e-6, atol=1e-6 * np.abs(reference).max())
    assert np.allclose(fisher @ x, g, atol=1e-6 * np.abs(g).max())
    assert np.allclose(U.T @ x_U, (U.T @ x_U).T, atol=1e-8 * np.abs(x_U).max())  # off the null space


def test_damped_natural_gradient_solves_the_damped_system():
    n, k, damping = 8, 2, 0.05
    w, d, U, rng = _point(n, k, seed=3)
    mu = LowRankGaussian(w, d, U)
    _, _, _, fisher = _dense(n, k, d, U)
    delta = rng.normal(size=n)
    _, g_d, g_U = mu.score(delta)
    g = np.concatenate([g_d, g_U.ravel()])
    x_d, x_U = mu.natural_gradient(delta, iterations=200, damping=damping)
    ridge = damping * np.mean(np.diag(fisher))
    expected = np.linalg.solve(fisher + ridge * np.eye(len(g)), g)
    assert np.allclose(np.concatenate([x_d, x_U.ravel()]), expected, rtol=1e-6, atol=1e-8)


def test_learner_draws_have_the_covariance_it_holds_and_its_layout():
    controller = controller_for("crawler")
    n, k = controller.n_params, 3
    learner = make_learner("npg-w-lowrank", controller, [np.random.default_rng(0)], rank=k,
                           task_defaults=tasks.get("crawler").learner_defaults)
    assert learner.theta.shape == (1, n * (k + 2))
    theta = learner.theta[0].copy()
    w, d, U = theta[:n], theta[n:2 * n], theta[2 * n:].reshape(n, k)
    assert np.all(d == learner.hparams["init_std"]) and np.all(U != 0)
    first = learner.draw()[0][0]
    xi = np.random.default_rng(0).standard_normal(n + k)  # the trial's generator: ξ (n), then η (k)
    assert np.allclose(first, w + d * xi[:n] + U @ xi[n:], rtol=0, atol=1e-14)
    U = U / learner.hparams["init_rank_std"]  # correlations the sample covariance can see (UUᵀ entries ~ 1)
    learner.theta[0, 2 * n:] = U.ravel()
    draws = np.array([learner.draw()[0][0] for _ in range(3000)])  # each draw solves F⁻¹∇ too: few
    cov = np.diag(d ** 2) + U @ U.T
    std = np.sqrt(np.diag(cov))
    assert np.abs((np.cov(draws.T) - cov) / np.outer(std, std)).max() < 0.1  # s.e. about 0.026 here
    assert np.abs((draws.mean(0) - w) / std).max() < 0.1 and np.abs(U @ U.T / np.outer(std, std)).max() > 0.4
    assert np.allclose(learner.exploration_scale()[0], np.sqrt(np.diag(cov)))
    _, g = learner.draw()
    assert np.allclose(g[0, :n], learner._xi[0, :n] * d + U @ learner._xi[0, n:])  # w's part: δ


def test_damping_keeps_the_crawlers_exploration_from_running_away():
    """On the real crawler (600 steps, seed 7): undamped (λ = 0), the redundant directions of D² + UUᵀ take
    outsized steps and the exploration std runs off by two orders of magnitude (why the default damps);
    with the default λ it stays near σ₀ = 1."""
    from npgpe.training.api import train

    def largest_std(damping):
        result = train({"task": "crawler", "learner": "npg-w-lowrank", "steps": 600, "trials": 1, "seed": 7,
                        "workers": 1, "window": 100, "hparams": {"damping": damping}})
        return float(np.max(result["curves"]["scale_path"]))

    assert largest_std(0.0) > 100.0
    assert largest_std(1e-2) < 5.0


def test_a_runaway_covariance_is_a_diverged_error_naming_the_learner_and_trial():
    from npgpe.algorithms import DivergedError

    controller = controller_for("crawler")
    learner = make_learner("npg-w-lowrank", controller, [np.random.default_rng(0), np.random.default_rng(1)],
                           task_defaults=tasks.get("crawler").learner_defaults)
    n = controller.n_params
    learner.theta[1, 2 * n:] = 1e300  # UUᵀ overflows in trial 1
    with pytest.raises(DivergedError, match=r"npg-w-lowrank: .*trial 1 .*not finite"):
        learner.ask()


@pytest.mark.parametrize("n, k, ridge", [(9, 3, 0.0), (9, 3, 0.2), (4, 1, 0.0), (1, 2, 0.0)])
def test_closed_form_block_inverse_equals_lapack(n, k, ridge):
    """The preconditioner's closed form (eigenbasis of H, Sherman–Morrison, Schur complement) against
    numpy's inverse of each block with the same ridge; n = 1 < k = 2 makes the blocks singular but for
    the 10⁻⁸ ridge, so there the check is that it inverts the ridged block (to its condition number)."""
    w, d, U, _ = _point(n, k, seed=n * k)
    mu = LowRankGaussian(w, d, U)
    blocks = mu._blocks()
    rho = ridge + 1e-8 * np.trace(blocks, axis1=1, axis2=2)
    expected = np.linalg.inv(blocks + rho[:, None, None] * np.eye(k + 1))
    got = mu._blocks_inverse(ridge)
    if n <= k:
        assert np.all(np.isfinite(got))
        assert np.allclose((blocks + rho[:, None, None] * np.eye(k + 1)) @ got, np.eye(k + 1), atol=1e-3)
        return
    scale = np.abs(expected).max(axis=(1, 2))[:, None, None]
    assert np.allclose(got / scale, expected / scale, atol=1e-8)


@pytest.mark.parametrize("case", ["floor", "axis"])
def test_hard_points_solve_to_the_damped_systems_solution_within_the_default_iterations(case):
    """d at the learners' floor 10⁻³ in one coordinate, or a column of U along an axis (d and U then nearly
    duplicate each other): the default iteration cap and damping still solve (F + λ f̄ I) x = ∇."""
    n, k, damping = 12, 2, 1e-2
    w, d, U, rng = _point(n, k, seed=21)
    if case == "floor":
        d[3] = 1e-3
    else:
        U[:, 0] = 0.0
        U[5, 0] = 1.3
    mu = LowRankGaussian(w, d, U)
    _, _, _, fisher = _dense(n, k, d, U)
    delta = d * rng.normal(size=n) + U @ rng.normal(size=k)
    _, g_d, g_U = mu.score(delta)
    g = np.concatenate([g_d, g_U.ravel()])
    iterations = make_learner("npg-w-lowrank", controller_for("crawler"), [rng]).hparams["cg_iterations"]
    x_d, x_U = mu.natural_gradient(delta, iterations=iterations, damping=damping)
    matrix = fisher + damping * np.mean(np.diag(fisher)) * np.eye(len(g))
    assert np.allclose(matrix @ np.concatenate([x_d, x_U.ravel()]), g, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_an_overflowing_diagonal_is_a_diverged_error_too():
    """d² = inf makes D⁻² = 0 and the score a finite 0: still a runaway, not a zero step."""
    from npgpe.algorithms import DivergedError

    controller = controller_for("crawler")
    learner = make_learner("npg-w-lowrank", controller, [np.random.default_rng(0)],
                           task_defaults=tasks.get("crawler").learner_defaults)
    learner.theta[0, controller.n_params] = 1e160
    with pytest.raises(DivergedError, match="npg-w-lowrank: .*trial 0"):
        learner.ask()
