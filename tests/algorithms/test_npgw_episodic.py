"""Episodic NPG(w) (npg-w-episodic, beyond the paper): one draw held per episode, Algorithm 1's natural
eligibility (eq. (5)) weighted by the episode's return. Checked against eq. (5) written densely here,
not through the library's packed implementation."""

from __future__ import annotations

import numpy as np
import pytest

from npgpe.algorithms import DivergedError, make_learner
from npgpe.algorithms.distributions import unflatten_cholesky


class ParameterSpace:
    n_controls, n_state = 1, 1

    def __init__(self, n):
        self.n_params = n


def dense_natural_eligibility(w, chol, w_tilde):
    """(w̃ − w, eq. (5)) for C upper triangular: ξ = C⁻ᵀ(w̃ − w), (triu(ξξᵀ) − ½diag(ξξᵀ) − ½I) C."""
    xi = np.linalg.solve(chol.T, w_tilde - w)
    outer = np.outer(xi, xi)
    factor = np.triu(outer) - 0.5 * np.diag(np.diag(outer)) - 0.5 * np.eye(len(w))
    return w_tilde - w, factor @ chol


def fitness(w_tilde):
    return -((w_tilde - np.array([1.0, -2.0, 0.5])) ** 2).sum()


@pytest.mark.parametrize("normalise", [0, 1])
@pytest.mark.parametrize("symmetric", [0, 1])
def test_three_generations_take_the_natural_gradient_step_on_their_returns(symmetric, normalise):
    """θ ← θ + α (1/P) Σ_j A_j g_j with A_j = F_j − b, or (normalise) (F_j − b)/√v, v the running mean of
    (F − b)² over the generations, this one included."""
    hp = {"samples": 3, "symmetric": symmetric, "horizon": 1, "alpha": 0.05, "exploration_step": 0.5,
          "baseline_rate": 0.3, "init_std": 0.7, "init_mean": 0.2, "normalise_advantages": normalise}
    learner = make_learner("npg-w-episodic", ParameterSpace(3), [np.random.default_rng(11)], **hp)
    n, P = 3, learner.population_size
    assert P == 3 * (1 + symmetric)
    theta, baseline, squares = learner.theta[0].copy(), None, []
    for _ in range(3):
        w, chol = unflatten_cholesky(theta, n)
        asked, scores = [], []
        for _ in range(P):
            w_tilde = learner.ask()[0]
            asked.append(w_tilde)
            scores.append(fitness(w_tilde))
            learner.tell(np.array([scores[-1]]))
        scores = np.array(scores)
        if symmetric:  # ξ, −ξ: the pair's candidates mirror each other about w
            pairs = np.array(asked)[0::2] + np.array(asked)[1::2]
            np.testing.assert_allclose(pairs, np.broadcast_to(2 * w, pairs.shape), atol=1e-12)
        baseline = scores.mean() if baseline is None else baseline
        squares.append(((scores - baseline) ** 2).mean())
        v = squares[0]
        for later in squares[1:]:  # v = (1 − ρ) v + ρ · the generation's mean square
            v = (1 - hp["baseline_rate"]) * v + hp["baseline_rate"] * later
        scale = np.sqrt(v) if normalise else 1.0
        step_w, step_c = np.zeros(n), np.zeros((n, n))
        for w_tilde, score in zip(asked, scores):
            g_w, g_c = dense_natural_eligibility(w, chol, w_tilde)
            step_w += (score - baseline) / scale * g_w / P
            step_c += (score - baseline) / scale * g_c / P
        new_w, new_chol = w + hp["alpha"] * step_w, chol + hp["alpha"] * hp["exploration_step"] * step_c
        got_w, got_chol = unflatten_cholesky(learner.theta[0], n)
        np.testing.assert_allclose(got_w, new_w, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(got_chol, np.triu(new_chol), rtol=1e-11, atol=1e-13)
        baseline = baseline + hp["baseline_rate"] * (scores.mean() - baseline)
        theta = learner.theta[0].copy()
    assert learner.generations[0] == 3


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the raw run at × 1000 overflows, on purpose
def test_normalised_the_step_does_not_depend_on_the_returns_scale():
    """With normalise = 1, fitness × 1000 or × 0.001 gives the same run (up to rounding); raw, × 0.001 a
    different one (and × 1000 a diverging one)."""
    def run(factor, normalise):
        learner = make_learner("npg-w-episodic-sym", ParameterSpace(3), [np.random.default_rng(4)], horizon=1,
                               alpha=0.1, normalise_advantages=normalise)
        for _ in range(20 * learner.population_size):
            learner.tell(np.array([factor * fitness(learner.ask()[0])]))
        return learner.theta[0].copy()
    reference = run(1.0, 1)
    for factor in (1000.0, 0.001):
        np.testing.assert_allclose(run(factor, 1), reference, rtol=1e-9, atol=1e-12)
    assert not np.allclose(run(0.001, 0), run(1.0, 0), rtol=1e-3)
    with pytest.raises(DivergedError):  # raw, the same α on returns 1000 times larger runs away
        run(1000.0, 0)


def test_it_climbs_a_quadratic_in_parameter_space():
    learner = make_learner("npg-w-episodic", ParameterSpace(3), [np.random.default_rng(k) for k in range(3)],
                           samples=2, symmetric=1, horizon=1, alpha=0.05, init_std=0.5)
    target = np.array([1.0, -2.0, 0.5])
    start = np.abs(learner.mean_params - target).max()
    for _ in range(4000):
        w = learner.ask()
        learner.tell(-((w - target) ** 2).sum(axis=1))
    assert np.abs(learner.mean_params - target).max() < 0.05 * start


def test_a_generation_on_an_episodic_task_is_scored_by_its_returns():
    learner = make_learner("npg-w-episodic", ParameterSpace(2), [np.random.default_rng(3)], samples=2)
    learner.episodic = True
    before = learner.theta.copy()
    for episode in range(2):  # two episodes of 3 steps: one candidate each, then the update
        for _ in range(3):
            learner.ask()
            learner.tell(np.array([1.0 + episode]))
        learner.end_episodes(np.array([True]))
    assert learner.generations[0] == 1 and not np.array_equal(learner.theta, before)


@pytest.mark.parametrize("n, pairs", [(6, 5), (16, 6), (102, 9)])
def test_the_symmetric_variant_draws_nes_population_in_antithetic_pairs(n, pairs):
    """npg-w-episodic-sym: samples = 0 draws ⌈λ/2⌉ pairs, λ = 4 + ⌊3 ln n⌋ (n = 6: λ = 9; 16: 12; 102: 17),
    and every pair mirrors about w."""
    assert -(-(4 + int(np.floor(3 * np.log(n)))) // 2) == pairs
    learner = make_learner("npg-w-episodic-sym", ParameterSpace(n), [np.random.default_rng(2)], horizon=1)
    assert learner.population_size == 2 * pairs
    w = learner.mean_params[0].copy()
    asked = []
    for _ in range(learner.population_size):
        asked.append(learner.ask()[0])
        learner.tell(np.array([0.0]))
    asked = np.array(asked)
    np.testing.assert_allclose(asked[0::2] + asked[1::2], np.broadcast_to(2 * w, (pairs, n)), atol=1e-12)
    assert len({tuple(a) for a in asked}) == 2 * pairs


def test_samples_zero_without_symmetric_draws_the_whole_nes_population():
    learner = make_learner("npg-w-episodic", ParameterSpace(16), [np.random.default_rng(2)], samples=0)
    assert learner.population_size == 12


@pytest.mark.parametrize("name", ["npg-w-episodic", "npg-w-episodic-sym"])
def test_a_state_saved_mid_generation_continues_the_same_run(name):
    """θ, the held draws, b and v (normalised) round-trip through state_dict: the restored learner,
    with the generator as it was, asks what the original asks; without v the state is refused."""
    import copy

    def play(learner, steps):
        for _ in range(steps):
            learner.tell(np.array([fitness(learner.ask()[0])]))

    rng = np.random.default_rng(8)
    learner = make_learner(name, ParameterSpace(3), [rng], horizon=2)
    play(learner, 7 * learner.population_size + 3)  # inside a generation
    saved, saved_rng = copy.deepcopy(learner.state_dict()), copy.deepcopy(rng)
    assert np.isfinite(saved["square"]).all()
    play(learner, 5 * learner.population_size)
    restored = make_learner(name, ParameterSpace(3), [saved_rng], horizon=2)
    restored.load_state_dict(saved)
    play(restored, 5 * restored.population_size)
    assert np.array_equal(restored.theta, learner.theta) and np.array_equal(restored.ask(), learner.ask())
    with pytest.raises((KeyError, ValueError), match="square"):
        make_learner(name, ParameterSpace(3), [saved_rng], horizon=2).load_state_dict(
            {k: v for k, v in saved.items() if k != "square"})
