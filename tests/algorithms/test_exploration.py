"""μ(w̃|θ): log-density, gradients and eq. (5) against independent computations."""

import numpy as np
import pytest

from npgpe import CholeskyGaussian, DiagonalGaussian, controllers
from npgpe.algorithms import make_learner
from npgpe.algorithms.distributions import flatten_cholesky, theta_dim, unflatten_cholesky
from npgpe.training import controller_for


def random_theta(rng, n):
    mean = rng.normal(size=n)
    chol = np.triu(rng.normal(size=(n, n)) * 0.4)
    chol[np.diag_indices(n)] = rng.uniform(0.5, 1.5, size=n) * rng.choice([1.0, 1.0, -1.0], size=n)
    return mean, chol


def upper_coordinates(n):
    return [(i, j) for i in range(n) for j in range(i, n)]


def exact_fisher(mean, chol):
    """F_ab = ∂_a mᵀ Σ⁻¹ ∂_b m + ½ tr(Σ⁻¹ ∂_aΣ Σ⁻¹ ∂_bΣ) over θ = [w, upper entries of C]."""
    n = mean.size
    sigma_inv = np.linalg.inv(chol.T @ chol)
    d_mean, d_sigma = [], []
    for a in range(n):
        e = np.zeros(n)
        e[a] = 1.0
        d_mean.append(e)
        d_sigma.append(np.zeros((n, n)))
    for i, j in upper_coordinates(n):
        unit = np.zeros((n, n))
        unit[i, j] = 1.0
        d_mean.append(np.zeros(n))
        d_sigma.append(unit.T @ chol + chol.T @ unit)
    d = len(d_mean)
    fisher = np.empty((d, d))
    for a in range(d):
        for b in range(d):
            fisher[a, b] = (d_mean[a] @ sigma_inv @ d_mean[b]
                            + 0.5 * np.trace(sigma_inv @ d_sigma[a] @ sigma_inv @ d_sigma[b]))
    return fisher


def independent_log_density(w_tilde, mean, cov):
    n = mean.size
    diff = w_tilde - mean
    return -0.5 * (n * np.log(2 * np.pi) + np.log(np.linalg.det(cov)) + diff @ np.linalg.inv(cov) @ diff)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_eq5_is_the_inverse_fisher_times_the_gradient(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        mean, chol = random_theta(rng, n)
        mu = CholeskyGaussian(mean, chol)
        w_tilde, _ = mu.sample(rng)
        gradient = flatten_cholesky(*mu.grad_log_prob(w_tilde))
        expected = np.linalg.solve(exact_fisher(mean, chol), gradient)
        natural = flatten_cholesky(*mu.natural_grad_log_prob(w_tilde))
        assert natural.shape == (theta_dim(n),)
        np.testing.assert_allclose(natural, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_grad_log_prob_matches_finite_differences(n):
    rng = np.random.default_rng(10 + n)
    mean, chol = random_theta(rng, n)
    w_tilde = CholeskyGaussian(mean, chol).sample(rng)[0]
    theta = flatten_cholesky(mean, chol)
    h = 1e-6
    numeric = np.empty_like(theta)
    for a in range(theta.size):
        step = np.zeros_like(theta)
        step[a] = h
        up = CholeskyGaussian(*unflatten_cholesky(theta + step, n)).log_prob(w_tilde)
        down = CholeskyGaussian(*unflatten_cholesky(theta - step, n)).log_prob(w_tilde)
        numeric[a] = (up - down) / (2 * h)
    analytic = flatten_cholesky(*CholeskyGaussian(mean, chol).grad_log_prob(w_tilde))
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("n", [1, 3, 5])
def test_log_prob_and_cov_against_the_textbook_density(n):
    rng = np.random.default_rng(20 + n)
    mean, chol = random_theta(rng, n)
    mu = CholeskyGaussian(mean, chol)
    np.testing.assert_allclose(mu.cov, chol.T @ chol, rtol=1e-13, atol=1e-13)
    for _ in range(4):
        w_tilde = rng.normal(size=n) * 2
        assert mu.log_prob(w_tilde) == pytest.approx(independent_log_density(w_tilde, mean, chol.T @ chol), rel=1e-10)


def test_batched_distribution_equals_per_row():
    rng = np.random.default_rng(3)
    rows = [random_theta(rng, 3) for _ in range(4)]
    batch = CholeskyGaussian(np.stack([m for m, _ in rows]), np.stack([c for _, c in rows]))
    w_tilde = rng.normal(size=(4, 3))
    natural_mean, natural_chol = batch.natural_grad_log_prob(w_tilde)
    for k, (mean, chol) in enumerate(rows):
        single = CholeskyGaussian(mean, chol)
        assert np.array_equal(single.natural_grad_log_prob(w_tilde[k])[1], natural_chol[k])
        assert np.array_equal(single.log_prob(w_tilde[k]), batch.log_prob(w_tilde)[k])


def test_sample_statistics_and_the_xi_it_returns():
    rng = np.random.default_rng(4)
    mean, chol = random_theta(rng, 3)
    n_samples = 200_000
    mu = CholeskyGaussian(np.tile(mean, (n_samples, 1)), np.tile(chol, (n_samples, 1, 1)))
    w_tilde, xi = mu.sample(rng)
    np.testing.assert_allclose(w_tilde.mean(0), mean, atol=0.02)
    np.testing.assert_allclose(np.cov(w_tilde.T), chol.T @ chol, atol=0.03)
    np.testing.assert_allclose(mu.whiten(w_tilde), xi, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(xi.std(0), 1.0, atol=0.01)


def test_sample_with_one_generator_per_trial_is_the_trials_own_draw():
    rng = np.random.default_rng(5)
    rows = [random_theta(rng, 2) for _ in range(3)]
    batch = CholeskyGaussian(np.stack([m for m, _ in rows]), np.stack([c for _, c in rows]))
    w_batch, _ = batch.sample([np.random.default_rng(s) for s in range(3)])
    for k, (mean, chol) in enumerate(rows):
        w_single, _ = CholeskyGaussian(mean[None], chol[None]).sample([np.random.default_rng(k)])
        assert np.array_equal(w_batch[k], w_single[0])
    with pytest.raises(ValueError, match="generators"):
        batch.sample([np.random.default_rng(0)] * 2)


def _with_theta(name: str, n: int, theta: np.ndarray, k0: int, k1: int):
    """Learner ``name`` on n weights for trials k0..k1 − 1 of ``theta`` (K, d), trial k drawing from
    Generator 100 + k."""
    learner = make_learner(name, controllers.Linear(n_state=n), [np.random.default_rng(100 + k) for k in range(k0, k1)])
    learner.theta = theta[k0:k1].copy()
    return learner


@pytest.mark.parametrize("n", [1, 3, 6, 40])
def test_natural_draw_is_algorithm_1_lines_3_and_5(n):
    """NPG(w)'s draw: w̃ = Cᵀξ + w with ξ from each trial's Generator, and g = eq. (5) at that
    w̃, against the dense-matrix forms (Cᵀξ by matmul; F⁻¹∇log μ as (w̃ − w, (triu(ξξᵀ) − ½diag(ξξᵀ) − ½I)C));
    a batch of K equals K single draws bit for bit, and reused buffers keep no state between calls."""
    rng = np.random.default_rng(n)
    rows = [random_theta(rng, n) for _ in range(4)]
    theta = np.stack([flatten_cholesky(m, c) for m, c in rows])
    def learner(k0, k1):
        return _with_theta("npg-w", n, theta, k0, k1)

    batched = learner(0, len(rows))
    for _ in range(2):  # the second call sees the buffers the first one left
        batched.rngs = [np.random.default_rng(100 + k) for k in range(len(rows))]
        w_tilde, g = batched.draw()
        for k, (mean, chol) in enumerate(rows):
            xi = np.random.default_rng(100 + k).standard_normal(n)
            np.testing.assert_allclose(w_tilde[k], chol.T @ xi + mean, rtol=1e-12, atol=1e-12)
            y = np.outer(xi, xi)
            grad_chol = (np.triu(y) - 0.5 * np.diag(np.diag(y)) - 0.5 * np.eye(n)) @ chol
            np.testing.assert_allclose(g[k], flatten_cholesky(w_tilde[k] - mean, grad_chol), rtol=1e-12, atol=1e-12)
            single_w, single_g = learner(k, k + 1).draw()
            assert single_w.tobytes() == w_tilde[k:k + 1].tobytes() and single_g.tobytes() == g[k:k + 1].tobytes()


@pytest.mark.parametrize("n", [1, 3, 6, 40])
def test_vanilla_draw_is_the_textbook_gradient_on_the_packed_layout(n):
    """VPG(w)'s draw: w̃ = Cᵀξ + w and g = ∇_θ log μ at w̃, against dense numpy (Cᵀξ by matmul,
    Σ̃⁻¹(w̃ − w) by a solve, ∇_C = triu(ξ (C⁻¹ξ)ᵀ) − diag(1/C_ii)); the same bits as the dense
    distribution's loops (``CholeskyGaussian.sample`` and ``grad_log_prob``); a batch equals single draws."""
    rng = np.random.default_rng(50 + n)
    rows = [random_theta(rng, n) for _ in range(3)]
    theta = np.stack([flatten_cholesky(m, c) for m, c in rows])

    def learner(k0, k1):
        return _with_theta("vpg-w", n, theta, k0, k1)

    w_tilde, g = learner(0, len(rows)).draw()
    for k, (mean, chol) in enumerate(rows):
        xi = np.random.default_rng(100 + k).standard_normal(n)
        np.testing.assert_allclose(w_tilde[k], chol.T @ xi + mean, rtol=1e-12, atol=1e-12)
        eta = np.linalg.solve(chol.T @ chol, w_tilde[k] - mean)
        grad_chol = np.triu(np.outer(xi, np.linalg.solve(chol, xi))) - np.diag(1.0 / np.diag(chol))
        np.testing.assert_allclose(g[k], flatten_cholesky(eta, grad_chol), rtol=1e-9, atol=1e-9)
        dense = CholeskyGaussian(mean, chol)
        dense_w, dense_xi = dense.sample(np.random.default_rng(100 + k))
        assert w_tilde[k].tobytes() == dense_w.tobytes()
        assert g[k].tobytes() == flatten_cholesky(*dense.grad_log_prob(dense_w, dense_xi)).tobytes()
        single_w, single_g = learner(k, k + 1).draw()
        assert single_w.tobytes() == w_tilde[k:k + 1].tobytes() and single_g.tobytes() == g[k:k + 1].tobytes()


def test_rejects_a_lower_triangular_factor():
    with pytest.raises(ValueError, match="upper triangular"):
        CholeskyGaussian(np.zeros(2), np.array([[1.0, 0.0], [0.5, 1.0]]))


@pytest.mark.parametrize("n", [1, 2, 5])
def test_diagonal_natural_gradient_against_its_exact_fisher(n):
    rng = np.random.default_rng(30 + n)
    mean = rng.normal(size=n)
    std = rng.uniform(0.3, 2.0, size=n)
    mu = DiagonalGaussian(mean, std)
    w_tilde, _ = mu.sample(rng)
    # θ = [w, σ]: ∂m/∂w_i = e_i, ∂Σ/∂σ_i = 2σ_i e_i e_iᵀ in the Gaussian Fisher formula
    fisher = np.diag(np.concatenate([1 / std**2, 0.5 * (2 * std / std**2) ** 2]))
    gradient = np.concatenate(mu.grad_log_prob(w_tilde))
    np.testing.assert_allclose(np.concatenate(mu.natural_grad_log_prob(w_tilde)),
                               np.linalg.solve(fisher, gradient), rtol=1e-10, atol=1e-12)
    h = 1e-6
    theta = np.concatenate([mean, std])
    for a in range(2 * n):
        step = np.zeros(2 * n)
        step[a] = h
        up = DiagonalGaussian((theta + step)[:n], (theta + step)[n:]).log_prob(w_tilde)
        down = DiagonalGaussian((theta - step)[:n], (theta - step)[n:]).log_prob(w_tilde)
        assert gradient[a] == pytest.approx((up - down) / (2 * h), rel=1e-6, abs=1e-6)
    cov = np.diag(std**2)
    assert mu.log_prob(w_tilde) == pytest.approx(independent_log_density(w_tilde, mean, cov), rel=1e-10)


@pytest.mark.parametrize("controller", [controllers.Linear(), controllers.Linear(3, 2),
                                        controllers.SigmoidPerceptron()])
def test_controller_jacobian_matches_finite_differences(controller):
    rng = np.random.default_rng(6)
    s = rng.normal(size=(4, controller.n_state))
    w = rng.normal(size=(4, controller.n_params))
    jacobian = controller.jacobian(s, w)
    assert jacobian.shape == (4, controller.n_controls, controller.n_params)
    h = 1e-6
    for a in range(controller.n_params):
        step = np.zeros_like(w)
        step[:, a] = h
        numeric = (controller(s, w + step) - controller(s, w - step)) / (2 * h)
        np.testing.assert_allclose(jacobian[:, :, a], numeric, rtol=1e-6, atol=1e-8)


def test_controllers_of_the_paper():
    lqr = controller_for("lqr")
    assert (lqr.n_state, lqr.n_controls, lqr.n_params) == (1, 1, 1)
    assert np.array_equal(lqr(np.array([[2.0], [-1.0]]), np.array([[-0.5], [0.25]])), np.array([[-1.0], [-0.25]]))
    crawler = controller_for("crawler")
    assert (crawler.n_state, crawler.n_controls, crawler.n_params) == (3, 2, 6)
    s = crawler.state_from_observation(np.array([[0.2, 0.7]]))
    assert np.array_equal(s, np.array([[0.2, 0.7, 1.0]]))
    w = np.array([[1.0, -2.0, 0.5, 0.0, 3.0, -1.0]])
    expected = 1 / (1 + np.exp(-np.array([0.2 - 1.4 + 0.5, 2.1 - 1.0])))
    np.testing.assert_allclose(crawler(s, w)[0], expected, rtol=1e-14)
    with pytest.raises(ValueError, match="unknown task"):
        controller_for("cartpole")


@pytest.mark.parametrize("n", [1, 4, 9, 16])
def test_rank_one_eq5_equals_the_matrix_form_and_std_the_covariance(n):
    """The O(n²) evaluation of eq. (5) against the paper's matrix product, written with numpy's @."""
    rng = np.random.default_rng(100 + n)
    mean, chol = random_theta(rng, n)
    mu = CholeskyGaussian(mean, chol)
    w_tilde, xi = mu.sample(rng)
    np.testing.assert_allclose(w_tilde, chol.T @ xi + mean, rtol=1e-12, atol=1e-12)
    y = np.outer(xi, xi)
    expected = (np.triu(y) - 0.5 * np.diag(np.diag(y)) - 0.5 * np.eye(n)) @ chol
    _, grad_chol = mu.natural_grad_log_prob(w_tilde, xi)
    np.testing.assert_allclose(grad_chol, expected, rtol=1e-12, atol=1e-12)
    assert np.all(np.tril(grad_chol, -1) == 0.0)
    np.testing.assert_allclose(mu.std, np.sqrt(np.diag(chol.T @ chol)), rtol=1e-13)


@pytest.mark.parametrize("n", [1, 2, 5])
def test_gaussian_kl_against_the_dense_formula_and_monte_carlo(n):
    from npgpe.algorithms.distributions import gaussian_kl
    rng = np.random.default_rng(n)
    mean0, mean1 = rng.normal(size=(2, 3, n))
    chol0, chol1 = (np.triu(rng.normal(size=(3, n, n)), 1) + np.eye(n) * rng.uniform(0.5, 2.0, size=(3, 1, n))
                    for _ in range(2))
    cov0, cov1 = chol0.transpose(0, 2, 1) @ chol0, chol1.transpose(0, 2, 1) @ chol1
    d = mean1 - mean0
    dense = 0.5 * (np.trace(np.linalg.solve(cov1, cov0), axis1=1, axis2=2) + np.einsum("ki,kij,kj->k", d, np.linalg.inv(cov1), d)
                   - n + np.linalg.slogdet(cov1)[1] - np.linalg.slogdet(cov0)[1])
    kl = gaussian_kl(mean0, chol0, mean1, chol1)
    assert np.allclose(kl, dense, rtol=1e-10, atol=1e-12)
    assert np.all(kl > 0) and np.allclose(gaussian_kl(mean0, chol0, mean0, chol0), 0.0, atol=1e-12)
    # E_0[log p0 − log p1] by sampling from the first Gaussian
    p0, p1 = CholeskyGaussian(mean0, chol0), CholeskyGaussian(mean1, chol1)
    draws = np.stack([p0.sample(rng)[0] for _ in range(20000)])
    estimate = np.mean(p0.log_prob(draws) - p1.log_prob(draws), axis=0)
    spread = np.std(p0.log_prob(draws) - p1.log_prob(draws), axis=0) / np.sqrt(len(draws))
    assert np.all(np.abs(estimate - kl) < 5 * spread)
