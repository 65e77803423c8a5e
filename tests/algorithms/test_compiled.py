"""The compiled eq. (5) kernel (numba, optional) gives the numpy path's numbers bit for bit, on the
layouts NPG(w) calls it with, so a run is the same with or without numba."""

from __future__ import annotations

import numpy as np
import pytest

from npgpe.algorithms import compiled, distributions, make_learner

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba is not installed: pip install -e '.[fast]'")


def _numpy_path(monkeypatch):
    monkeypatch.setattr(compiled, "available", lambda: False)


@pytest.mark.parametrize("n, trials", [(32, 1), (33, 3), (101, 2)])
def test_the_kernel_gives_the_numpy_numbers_bit_for_bit(monkeypatch, n, trials):
    rng = np.random.default_rng(n)
    d = n * (n + 1) // 2
    xi = rng.normal(size=(trials, n))
    packed = rng.normal(size=(trials, d)) * rng.choice([0.0, 1.0, 1e-300, 1e300], size=(trials, d), p=[.3, .5, .1, .1])
    theta = np.concatenate([rng.normal(size=(trials, n)), packed], axis=1)  # θ's layout: C a strided view
    fast = distributions.natural_cholesky_gradient(xi, theta[:, n:], out=np.empty((trials, d + n))[:, n:])
    with monkeypatch.context() as patch:
        _numpy_path(patch)
        slow = distributions.natural_cholesky_gradient(xi, theta[:, n:])
    for a, b in zip(fast, slow):
        assert a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))  # signed zeros too


class _Controller:
    n_controls = n_state = 1
    n_params = 40


def test_npgw_steps_are_the_same_with_and_without_the_kernel(monkeypatch):
    def run():
        learner = make_learner("npg-w", _Controller(), [np.random.default_rng(k) for k in range(2)])
        rewards = np.random.default_rng(9)
        for _ in range(30):
            learner.ask()
            learner.tell(rewards.normal(size=2))
        return learner.theta

    fast = run()
    _numpy_path(monkeypatch)
    assert np.array_equal(fast, run())


def test_small_controllers_take_the_numpy_path(monkeypatch):
    def fail(*args):
        raise AssertionError("the kernel was called")

    monkeypatch.setattr(compiled, "natural_cholesky_gradient_row", fail)
    n = compiled.COMPILED_FROM - 1
    distributions.natural_cholesky_gradient(np.ones((1, n)), np.ones((1, n * (n + 1) // 2)))


@pytest.mark.parametrize("learner, hparams", [("npg-w", {}), ("npg-w-bounded", {}), ("vpg-w", {}),
                                              ("npg-w", {"baseline": "optimal-per-parameter"}),
                                              ("npg-w-diag", {"exploration_step": 1e300})])
def test_divergence_is_caught_at_the_same_step_with_the_same_message(monkeypatch, learner, hparams):
    """Steps of α = 1e300: θ overflows at the same step with the same message on both paths."""
    from npgpe.algorithms.base import DivergedError

    def diverge():
        learner_ = make_learner(learner, _Controller(), [np.random.default_rng(k) for k in range(2)],
                                alpha=1e300, **hparams)
        for step in range(50):
            learner_.ask()
            try:
                learner_.tell(np.array([1e300 * (-1) ** step, 0.5]))
            except DivergedError as error:
                return str(error), learner_.theta.copy()
        return None, learner_.theta.copy()

    fast = diverge()
    assert fast[0] is not None and "not finite" in fast[0]
    _numpy_path(monkeypatch)
    slow = diverge()
    assert fast[0] == slow[0] and np.array_equal(fast[1], slow[1])


def test_a_diagonal_that_overflows_to_minus_inf_is_floored_on_both_paths(monkeypatch):
    """The numpy path lifts the exploration factor's diagonal to min_std before its finite check, so a
    σ that overflows to −inf is committed as min_std, not a divergence; the compiled path decides alike.
    Step 2's α_σ (r − b) = 0.01 · 1e300 · (−1e10) = −1e308 sends σ to −inf wherever its trace exceeds ~1.8
    (and never to +inf: σ's eligibility ½(ξ² − 1)σ is ≥ −σ/2)."""
    from npgpe.algorithms.base import DivergedError

    def run(seed):
        learner = make_learner("npg-w-diag", _Controller(), [np.random.default_rng(seed)], alpha=0.01,
                               exploration_step=1e300, init_std=1.0)
        try:
            for r in (0.0, -1e10):
                learner.ask()
                learner.tell(np.array([r]))
        except DivergedError as error:
            return str(error)
        return learner.theta.copy()

    fast = [run(seed) for seed in range(6)]
    _numpy_path(monkeypatch)
    slow = [run(seed) for seed in range(6)]
    assert all(isinstance(theta, np.ndarray) and (theta[:, 40:] == 0.001).any() for theta in slow)  # σ floored
    for a, b in zip(fast, slow):
        assert type(a) is type(b) and (a == b if isinstance(a, str) else np.array_equal(a, b))


def test_shapes_the_kernel_cannot_index_take_the_numpy_path_and_its_errors():
    n = compiled.COMPILED_FROM
    d = n * (n + 1) // 2
    with pytest.raises(ValueError):
        distributions.natural_cholesky_gradient(np.ones((1, n)), np.ones((1, d - 1)))
    with pytest.raises(ValueError):  # not indexed out of bounds: numpy's own shape error
        distributions.natural_cholesky_gradient(np.ones((1, n)), np.ones((3, d)))
