"""Learners: batching bit for bit, state round trip, errors, eq. (3), and learning the LQR."""

import copy

import numpy as np
import pytest

import npgpe
from npgpe.algorithms import DivergedError, learner_class, learner_names, make_learner
from npgpe.training import default_hparams
from npgpe.training import Policy
from tasks import lqr
from npgpe.training import controller_for
import tasks

NAMES = ["npg-w", "npg-w-bounded", "npg-w-diag", "npg-w-lowrank", "vpg-w", "npg-u", "vpg-u", "nac-u"]
W_STAR = lqr.riccati_gain(0.9)


def generators(seeds):
    return [np.random.default_rng(seed) for seed in seeds]


def run_lqr(learner, env_rngs, steps, state=None):
    """Drive the LQR with its pure step function; returns the rewards (steps, K) and the last state."""
    s = np.zeros(learner.n_trials) if state is None else state
    rewards = np.empty((steps, learner.n_trials))
    policy = Policy(learner, learner.controller)
    for t in range(steps):
        u = policy.act(s[:, None])
        noise = np.array([lqr.NOISE_STD * g.standard_normal() for g in env_rngs])
        s, rewards[t] = lqr.step(s, u[:, 0], noise)
        policy.learn(rewards[t])
    return rewards, s


def run_toy_crawler(learner, steps):
    """A deterministic stand-in for the crawler: o ← u, reward = a centimetre-scale "progress" u₁ − o₁."""
    o = np.full((learner.n_trials, 2), 0.5)
    policy = Policy(learner, learner.controller)
    for _ in range(steps):
        u = policy.act(learner.controller.state_from_observation(o))
        policy.learn(0.01 * (np.clip(u[:, 0], 0, 1) - o[:, 0]) - 0.001 * (np.clip(u[:, 1], 0, 1) - 0.5) ** 2)
        o = np.clip(u, 0.0, 1.0)


# ----------------------------------------------------------------------------- interface and errors

@pytest.mark.parametrize("shape", [(1, 1), (3, 21), (2, 4, 7), (5, 1000)])
def test_ordered_dot_adds_in_index_order_row_by_row(shape):
    """Against Python floats added one at a time, k = 0, 1, ...: the same bits, and a row's sum the
    same whether it is computed alone or beside others (what keeps K batched trials equal to K single ones)."""
    from npgpe.algorithms.base import ordered_dot

    rng = np.random.default_rng(sum(shape))
    a, b = rng.normal(size=shape) * rng.lognormal(3, 2, size=shape), rng.normal(size=shape)
    got = ordered_dot(a, b)
    for index in np.ndindex(*shape[:-1]):
        total = float(a[index][0]) * float(b[index][0])
        for x, y in zip(a[index][1:].tolist(), b[index][1:].tolist()):
            total = total + x * y
        assert got[index] == total
        assert ordered_dot(a[index][None], b[index][None])[0] == total


def test_registry_aliases_and_defaults():
    variants = {"npg-w-episodic", "npg-w-episodic-sym"}  # Generational, tested in test_npgw_episodic.py
    assert set(NAMES) | {"npgpe"} | set(npgpe.algorithms.EPISODIC_LEARNERS) | variants == set(learner_names())
    assert learner_class("npgpe") is learner_class("npg-w")
    learner = make_learner("npgpe", controller_for("lqr"), generators([0]), task_defaults=tasks.get("lqr").learner_defaults)
    assert isinstance(learner, learner_class("npg-w"))
    assert learner.hparams == default_hparams("npg-w", "lqr") and learner.hparams["beta"] == 0.9
    assert default_hparams("nac-u", "crawler")["state_basis"] == "linear"
    overridden = make_learner("vpg-u", controller_for("lqr"), generators([0]), task_defaults=tasks.get("lqr").learner_defaults, alpha=0.5)
    assert overridden.hparams["alpha"] == 0.5
    assert npgpe.__version__ == "0.1.0" and npgpe.make_learner is make_learner


@pytest.mark.parametrize("name", NAMES)
def test_status_shapes(name):
    controller = controller_for("crawler")
    learner = make_learner(name, controller, generators(range(3)), task_defaults=tasks.get("crawler").learner_defaults)
    run_toy_crawler(learner, 5)
    status = {"theta": learner.theta, "mean_params": learner.mean_params,
              "exploration_scale": learner.exploration_scale(), "baseline": learner.baseline}
    m, n = controller.n_controls, controller.n_params
    d = {"npg-w": n * (n + 3) // 2, "npg-w-bounded": n * (n + 3) // 2, "vpg-w": n * (n + 3) // 2, "npg-w-diag": 2 * n, "npg-w-lowrank": 4 * n}.get(name, n + m * (m + 1) // 2)
    assert status["theta"].shape == (3, d)
    assert status["mean_params"].shape == (3, n) and np.array_equal(learner.mean_params, status["mean_params"])
    assert status["exploration_scale"].shape == (3, m if name.endswith("-u") else n)
    assert status["baseline"].shape == (3,)
    assert np.all(status["exploration_scale"] > 0)


@pytest.mark.parametrize("hparams, match", [
    ({"alpha": 0.0}, "alpha"), ({"alpha": -1e-3}, "alpha"), ({"alpha": float("nan")}, "alpha"),
    ({"beta": 1.0}, "beta"), ({"beta": -0.1}, "beta"), ({"beta": float("nan")}, "beta"),
    ({"init_std": 0.0}, "init_std"), ({"min_std": -1.0}, "min_std"), ({"alpha": "big"}, "alpha"),
    ({"learning_rate": 0.1}, "learning_rate"),
])
def test_bad_hyper_parameters_raise_value_error(hparams, match):
    with pytest.raises(ValueError, match=match):
        make_learner("npg-w", controller_for("lqr"), generators([0]), task_defaults=tasks.get("lqr").learner_defaults, **hparams)


@pytest.mark.parametrize("name, hparams, match", [
    ("npg-u", {"fisher_ridge": 0.0}, "fisher_ridge"),
    ("nac-u", {"discount": 1.0}, "discount"),
    ("nac-u", {"check_interval": 0}, "check_interval"),
    ("nac-u", {"state_basis": "cubic"}, "state_basis"),
    ("nac-u", {"beta": 0.9}, "beta"),  # NAC has no GPOMDP trace
])
def test_learner_specific_hyper_parameters_are_checked(name, hparams, match):
    with pytest.raises(ValueError, match=match):
        make_learner(name, controller_for("lqr"), generators([0]), task_defaults=tasks.get("lqr").learner_defaults, **hparams)


def test_unknown_names_raise_value_error():
    with pytest.raises(ValueError, match="npg-x"):
        make_learner("npg-x", controller_for("lqr"), generators([0]))
    with pytest.raises(ValueError, match="cartpole"):
        make_learner("npg-w", controller_for("lqr"), generators([0]), task_defaults=tasks.get("cartpole").learner_defaults)
    with pytest.raises(ValueError, match="npg-x"):
        default_hparams("npg-x", "lqr")


@pytest.mark.parametrize("name", NAMES)
def test_non_finite_reward_raises_diverged_error_naming_learner_and_trial(name):
    learner = make_learner(name, controller_for("lqr"), generators(range(3)), task_defaults=tasks.get("lqr").learner_defaults)
    run_lqr(learner, generators([7, 8, 9]), 3)
    policy = Policy(learner, learner.controller)
    policy.act(np.zeros((3, 1)))
    before = learner.state_dict()
    with pytest.raises(DivergedError, match=rf"{name}.*trial 1"):
        policy.learn(np.array([-1.0, np.nan, -1.0]))
    assert issubclass(DivergedError, FloatingPointError)
    for key, value in before.items():
        assert np.array_equal(learner.state_dict()[key], value), key


# ----------------------------------------------------------------------------- batching and state

#: beside each learner's defaults, NPG(u) with a trust region that binds in some trials and steps, not others,
#: and NAC(u) forced to update between its checks (its critic is solved only for the trials that need it)
BATCHED = [(name, {}) for name in NAMES] + [("npg-u", {"trust_kl": 0.02, "trust_window": 50, "alpha": 0.05}),
                                            ("nac-u", {"max_steps_between_updates": 30})]


@pytest.mark.parametrize("name, extra", BATCHED, ids=[n + ({"npg-u": "-trust", "nac-u": "-between-checks"}[n] if e else "") for n, e in BATCHED])
@pytest.mark.parametrize("task", ["lqr", "crawler"])
def test_batched_trials_equal_single_trial_runs_bit_for_bit(name, extra, task):
    seeds = [11, 12, 13]
    controller = controller_for(task)
    defaults = tasks.get(task).learner_defaults
    batched = make_learner(name, controller, generators(seeds), task_defaults=defaults, **extra)
    singles = [make_learner(name, controller, generators([seed]), task_defaults=defaults, **extra) for seed in seeds]
    if task == "lqr":
        run_lqr(batched, generators([21, 22, 23]), 400)
        for single, env_seed in zip(singles, [21, 22, 23]):
            run_lqr(single, generators([env_seed]), 400)
    else:
        run_toy_crawler(batched, 300)
        for single in singles:
            run_toy_crawler(single, 300)
    batched_state = batched.state_dict()
    assert not np.array_equal(batched.theta[0], batched.theta[1])
    for k, single in enumerate(singles):
        for key, value in single.state_dict().items():
            if value.ndim and value.shape[0] == 1:
                assert np.array_equal(batched_state[key][k], value[0]), key


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_round_trip_continues_bit_for_bit(name):
    controller = controller_for("lqr")
    learner_rngs, env_rngs = generators([1, 2]), generators([3, 4])
    learner = make_learner(name, controller, learner_rngs, task_defaults=tasks.get("lqr").learner_defaults)
    _, s = run_lqr(learner, env_rngs, 300)
    saved = learner.state_dict()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in saved.values())
    saved_rngs = copy.deepcopy(learner_rngs), copy.deepcopy(env_rngs)
    reference, _ = run_lqr(learner, env_rngs, 300, state=s.copy())

    restored_learner_rngs, restored_env_rngs = saved_rngs
    restored = make_learner(name, controller, restored_learner_rngs, task_defaults=tasks.get("lqr").learner_defaults)
    restored.load_state_dict(saved)
    continued, _ = run_lqr(restored, restored_env_rngs, 300, state=s.copy())
    assert np.array_equal(reference, continued)
    for key, value in learner.state_dict().items():
        assert np.array_equal(restored.state_dict()[key], value), key
    with pytest.raises(ValueError, match="theta"):
        restored.load_state_dict({**saved, "theta": np.zeros((5, 1))})


@pytest.mark.parametrize("name, alpha", [("npg-w", 1.0), ("npg-w-diag", 1.0), ("vpg-w", 0.03), ("npg-u", 0.3),
                                         ("vpg-u", 0.03)])
def test_floor_keeps_the_exploration_diagonal_at_min_std(name, alpha):
    """A reward that punishes exploration, r = −(a − ā)² (a = ψ(s, w̃) or u, ā = ψ(s, w)), drives the
    factor's diagonal down; the floor must hold it at exactly min_std (without one it goes below)."""
    min_std = 0.05
    controller = controller_for("lqr")
    learner = make_learner(name, controller, generators([0, 1]), task_defaults=tasks.get("lqr").learner_defaults, alpha=alpha, min_std=min_std,
                           init_std=0.3)
    policy = Policy(learner, controller)
    s = np.array([[1.0], [0.5]])
    diagonal = learner._diagonal_of_factor()
    steps_at_floor = 0
    for _ in range(300):
        mean = controller(s, learner.mean_params)
        policy.learn(-((policy.act(s) - mean) ** 2).sum(axis=1))
        assert np.all(learner.theta[:, diagonal] >= min_std)
        steps_at_floor += bool(np.any(learner.theta[:, diagonal] == min_std))
    assert steps_at_floor >= 20


# ----------------------------------------------------------------------------- eq. (3)

def test_online_fisher_of_eq3_converges_to_the_true_fim_of_the_control_policy():
    """π_U = N(w s, d²) on the LQR: F = diag(E[s²]/d², 2/d²) + λI (the cross term E[ε s (ε² − d²)] = 0)."""
    w, d, ridge = -0.5, 0.5, 1e-3
    learner = make_learner("npg-u", controller_for("lqr"), generators(range(8)), task_defaults=tasks.get("lqr").learner_defaults,
                           alpha=1e-12, init_mean=w, init_std=d, fisher_ridge=ridge, fisher_rate=0.0)
    run_lqr(learner, generators(range(100, 108)), 12_000)
    # s' = (1 + w)s + dξ + δ: stationary E[s²] = (d² + 0.5²)/(1 − (1 + w)²); truncation at ±4 is 5.6σ away
    mean_square_state = (d**2 + lqr.NOISE_STD**2) / (1 - (1 + w) ** 2)
    true_fisher = np.diag([mean_square_state / d**2, 2 / d**2]) + ridge * np.eye(2)
    estimate = learner.fisher.mean(axis=0)
    np.testing.assert_allclose(np.diag(estimate), np.diag(true_fisher), rtol=0.03)
    assert abs(estimate[0, 1]) < 0.03 * np.sqrt(true_fisher[0, 0] * true_fisher[1, 1])


def _lqr_fisher(w, d, ridge):
    mean_square_state = (d**2 + lqr.NOISE_STD**2) / (1 - (1 + w) ** 2)
    return np.diag([mean_square_state / d**2, 2 / d**2]) + ridge * np.eye(2)


@pytest.mark.parametrize("rate", [0.0, 2e-3])
def test_the_fisher_forgets_at_rate_kappa_and_follows_a_shrunken_std(rate):
    """The policy's std drops from 0.5 to 0.1 after 12 000 steps (the true F_ww grows 25×). After 3 000
    more, F_t with κ = 2·10⁻³ (memory ≈ 500 steps) is the new policy's Fisher; eq. (3)'s 1/t is still the
    time average of the two, (12 000 F_old + 3 000 F_new) / 15 000, one fifth of the new."""
    w, ridge = -0.5, 1e-3
    learner = make_learner("npg-u", controller_for("lqr"), generators(range(8)), task_defaults=tasks.get("lqr").learner_defaults,
                           alpha=1e-12, init_mean=w, init_std=0.5, fisher_ridge=ridge, fisher_rate=rate)
    _, s = run_lqr(learner, generators(range(100, 108)), 12_000)
    learner.theta[:, 1] = 0.1  # D = 0.1
    run_lqr(learner, generators(range(200, 208)), 3_000, state=s)
    old, new = _lqr_fisher(w, 0.5, ridge), _lqr_fisher(w, 0.1, ridge)
    expected = new if rate else (12_000 * old + 3_000 * new) / 15_000
    np.testing.assert_allclose(np.diag(learner.fisher.mean(axis=0)), np.diag(expected), rtol=0.1)


def test_the_trust_region_keeps_theta_within_delta_of_its_anchor_and_is_off_at_zero():
    """NPG(u) with δ = trust_kl: after every step ½(θ − θ_a)ᵀF_t(θ − θ_a) ≤ δ, with F_t recomputed here from
    the learner's own F_{t−1} and the step's eligibility (eq. (3) with κ); the bound binds on some steps, on
    the boundary; θ_a is θ of every N-th step; and δ = 0, or a δ it never reaches, gives the unbounded run
    bit for bit."""
    def lqr_learner(**extra):
        return make_learner("npg-u", controller_for("lqr"), generators(range(4)),
                            task_defaults=tasks.get("lqr").learner_defaults, alpha=0.05, fisher_rate=0.01, **extra)

    import types

    from npgpe.algorithms.gpomdp import GPOMDP

    delta, window = 0.02, 50
    bounded, free = lqr_learner(trust_kl=delta, trust_window=window), lqr_learner()
    unbounded, never_binding = lqr_learner(trust_kl=0.0), lqr_learner(trust_kl=1e12)
    free.limit_step = types.MethodType(GPOMDP.limit_step, free)  # the paper's step, whatever NPGU's does
    env = [generators(range(100, 104)) for _ in range(4)]
    s = np.zeros((4, 4))
    ridge = bounded.hparams["fisher_ridge"] * np.eye(bounded.theta.shape[1])
    binding = 0
    for t in range(1, 601):
        for i, learner in enumerate((bounded, free, unbounded, never_binding)):
            fisher_before, anchor = learner.fisher.copy(), learner.anchor.copy()
            u = Policy(learner, learner.controller).act(s[i][:, None])
            g = learner.eligibility.copy()
            noise = np.array([lqr.NOISE_STD * r.standard_normal() for r in env[i]])
            s[i], reward = lqr.step(s[i], u[:, 0], noise)
            learner.learn(reward)
            if learner is bounded:
                rate = max(1.0 / t, 0.01)
                fisher = (1 - rate) * fisher_before + rate * (g[:, :, None] * g[:, None, :] + ridge)
                away = learner.theta - anchor
                kl = 0.5 * np.array([a @ f @ a for a, f in zip(away, fisher)])
                assert np.all(kl <= delta * (1 + 1e-9)), (t, kl)
                binding += int(np.sum(np.isclose(kl, delta, rtol=1e-9)))
                if t % window == 0:
                    np.testing.assert_array_equal(learner.anchor, learner.theta)
                else:
                    np.testing.assert_array_equal(learner.anchor, anchor)
    assert binding >= 10
    np.testing.assert_array_equal(unbounded.theta, free.theta)
    np.testing.assert_array_equal(never_binding.theta, free.theta)  # a bound that never binds changes no bit
    assert not np.array_equal(bounded.theta, free.theta)


def test_an_unbounded_npg_u_keeps_the_state_it_had_before_the_trust_region():
    """δ = 0: no anchor in the state, so checkpoints written before the option existed load and continue;
    δ > 0: the anchor is state."""
    def state_keys(**extra):
        learner = make_learner("npg-u", controller_for("lqr"), generators([1]),
                               task_defaults=tasks.get("lqr").learner_defaults, **extra)
        return learner, set(learner.state_dict())

    learner, keys = state_keys()
    assert keys == {"theta", "steps", "trace", "eligibility", "has_eligibility", "fisher"} | {
        k for k in keys if k.startswith("baseline/")}
    old = {k: v for k, v in learner.state_dict().items()}  # what an older checkpoint holds
    fresh, _ = state_keys()
    fresh.load_state_dict(old)
    assert "anchor" in state_keys(trust_kl=0.1)[1]


def test_the_trust_region_resumes_from_its_state_bit_for_bit():
    """The anchor θ_a is state: a learner restored mid-window continues as the one that ran on."""
    def lqr_learner(rngs):
        return make_learner("npg-u", controller_for("lqr"), rngs, task_defaults=tasks.get("lqr").learner_defaults,
                            alpha=0.05, trust_kl=0.02, trust_window=70)

    learner_rngs, env_rngs = generators([1, 2]), generators([3, 4])
    whole = lqr_learner(learner_rngs)
    _, s = run_lqr(whole, env_rngs, 100)
    saved, saved_rngs = whole.state_dict(), (copy.deepcopy(learner_rngs), copy.deepcopy(env_rngs))
    assert not np.array_equal(saved["anchor"], saved["theta"])
    reference, _ = run_lqr(whole, env_rngs, 100, state=s.copy())
    resumed = lqr_learner(saved_rngs[0])
    resumed.load_state_dict(saved)
    continued, _ = run_lqr(resumed, saved_rngs[1], 100, state=s.copy())
    np.testing.assert_array_equal(continued, reference)


# ----------------------------------------------------------------------------- learning the LQR

STEPS = 20_000
SEEDS = range(5)


@pytest.fixture(scope="module")
def lqr_runs():
    runs = {}
    for name in NAMES:
        learner = make_learner(name, controller_for("lqr"), generators([100 + s for s in SEEDS]), task_defaults=tasks.get("lqr").learner_defaults)
        rewards, _ = run_lqr(learner, generators([200 + s for s in SEEDS]), STEPS)
        runs[name] = learner.mean_params[:, 0], rewards
    return runs


@pytest.mark.heavy
@pytest.mark.parametrize("name", NAMES)
def test_every_learner_improves_the_average_reward(lqr_runs, name):
    _, rewards = lqr_runs[name]
    first, last = rewards[:500].mean(axis=0), rewards[-2000:].mean(axis=0)
    assert np.all(last > first + 0.3), (first, last)
    assert last.mean() > 1.5 * lqr.EMPIRICAL_OPTIMUM


@pytest.mark.heavy
@pytest.mark.parametrize("name", ["npg-w", "nac-u"])
def test_npg_w_and_nac_u_reach_the_riccati_gain(lqr_runs, name):
    gains, _ = lqr_runs[name]
    assert abs(gains.mean() - W_STAR) < 0.05, gains
    assert np.all(np.abs(gains - W_STAR) < 0.12), gains


@pytest.mark.slow
@pytest.mark.parametrize("name", ["npg-w", "nac-u"])
def test_npg_w_and_nac_u_reach_the_riccati_gain_over_ten_seeds(name):
    seeds = range(10)
    learner = make_learner(name, controller_for("lqr"), generators([300 + s for s in seeds]), task_defaults=tasks.get("lqr").learner_defaults)
    run_lqr(learner, generators([400 + s for s in seeds]), 50_000)
    gains = learner.mean_params[:, 0]
    assert abs(gains.mean() - W_STAR) < 0.05, gains
    assert np.all(np.abs(gains - W_STAR) < 0.1), gains


@pytest.mark.parametrize("name", ["npg-w", "npg-w-diag", "vpg-w", "npg-u", "vpg-u"])
def test_exploration_step_scales_only_the_exploration_factor(name):
    controller = controller_for("crawler")
    n = controller.n_params
    steps = {}
    for ratio in (1.0, 0.25, 0.0):
        learner = make_learner(name, controller, generators([5, 6]), task_defaults=tasks.get("crawler").learner_defaults, exploration_step=ratio)
        before = learner.theta.copy()
        policy = Policy(learner, controller)
        policy.act(np.array([[0.2, 0.7, 1.0], [0.9, 0.1, 1.0]]))
        policy.learn(np.array([0.3, -0.2]))
        policy.act(np.array([[0.4, 0.5, 1.0], [0.6, 0.3, 1.0]]))  # the step that uses b ≠ r
        policy.learn(np.array([0.5, -0.4]))
        steps[ratio] = learner.theta - before
    np.testing.assert_allclose(steps[0.25][:, :n], steps[1.0][:, :n], rtol=1e-12, atol=0)
    np.testing.assert_allclose(steps[0.25][:, n:], 0.25 * steps[1.0][:, n:], rtol=1e-12, atol=1e-15)
    assert np.all(steps[0.0][:, n:] == 0.0) and np.any(steps[1.0][:, n:] != 0.0)


def test_bounded_npg_w_limits_the_relative_change_of_c_and_leaves_w_as_algorithm_1():
    """npg-w-bounded: ‖ΔC‖_F ≤ κ‖C‖_F each update; w moves exactly as in npg-w from the same state."""
    controller = controller_for("crawler")
    n, kappa = controller.n_params, 0.01
    bounded = make_learner("npg-w-bounded", controller, generators([3, 4]), task_defaults=tasks.get("crawler").learner_defaults, max_relative_change=kappa)
    plain = make_learner("npg-w", controller, generators([3, 4]), task_defaults=tasks.get("crawler").learner_defaults)
    binding = 0
    for t in range(200):
        plain.load_state_dict(bounded.state_dict())
        before = bounded.theta.copy()
        assert np.array_equal(plain.ask(), bounded.ask())
        r = np.array([0.05 * np.sin(t), -0.03 * np.cos(t)])
        plain.tell(r)
        bounded.tell(r)
        step_c = bounded.theta[:, n:] - before[:, n:]
        plain_c = plain.theta[:, n:] - before[:, n:]
        allowed = kappa * np.linalg.norm(before[:, n:], axis=1)
        assert np.all(np.linalg.norm(step_c, axis=1) <= allowed * (1 + 1e-12))
        binding += int(np.sum(np.linalg.norm(plain_c, axis=1) > allowed))
        np.testing.assert_array_equal(bounded.theta[:, :n], plain.theta[:, :n])
    assert binding > 20  # the bound was active, not idle


# ----------------------------------------------------------------------------- exploration under pure noise

#: The largest factor by which the crawler defaults may grow the exploration scale (mean over trials of
#: the largest std at the end over its start) in 20 000 steps of rewards that do not depend on the action.
#: The true gradient is then 0; NPG(w) with α = 0.316 (the 20 000-step tuning) grew it 19× (mean; 98× max),
#: with the default α = 0.1 about 2.2× (docs/RESULTS.md, "The paper's baseline").
NOISE_GROWTH_LIMIT = 3.0


@pytest.mark.heavy
@pytest.mark.parametrize("name", ["npg-w", "npg-u", "nac-u"])
def test_crawler_defaults_do_not_inflate_exploration_under_action_independent_rewards(name):
    """r ~ N(0, 0.02²) whatever the action (the crawler's progress scale), s = [u_prev, 1]."""
    controller = controller_for("crawler")
    trials, steps = 16, 20_000
    learner = make_learner(name, controller, generators(range(500, 500 + trials)), task_defaults=tasks.get("crawler").learner_defaults)
    rewards = generators(range(900, 900 + trials))
    policy = Policy(learner, controller)
    start = learner.exploration_scale().max(axis=1)
    o = np.full((trials, 2), 0.5)
    for _ in range(steps):
        u = policy.act(controller.state_from_observation(o))
        policy.learn(np.array([0.02 * g.standard_normal() for g in rewards]))
        o = np.clip(u, 0.0, 1.0)
    growth = learner.exploration_scale().max(axis=1) / start
    assert growth.mean() <= NOISE_GROWTH_LIMIT, (growth.mean(), growth.max())


def test_nac_u_against_a_per_trial_reference_that_solves_its_critic_every_step():
    """NAC(u)'s critic and actor (Peters & Schaal 2008, LSTD-Q(λ)) recomputed per trial in plain numpy from
    the learner's own features φ̂_t and rewards: z ← λz + φ̂_t, A ← A + z(φ̂_t − γφ̃_t)ᵀ, b ← b + z r_t,
    [v, g̃] = (A + εI)⁻¹b solved at every step; every check_interval steps g̃ is compared with the previous
    estimate; on an angle below the tolerance (or after max_steps_between_updates) θ ← θ + αg̃, the
    exploration floored, and A, b, z forgotten. The learner solves only where it compares or updates."""
    hp = {"check_interval": 3, "max_steps_between_updates": 7, "angle_tolerance_deg": 30.0, "lstd_lambda": 0.5}
    learner = make_learner("nac-u", controller_for("lqr"), generators([31, 32, 33]),
                           task_defaults=tasks.get("lqr").learner_defaults, **hp)
    h, K, d = learner.hparams, *learner.theta.shape
    m = learner.n_state_features
    p = m + d
    z, A, b = np.zeros((K, p)), np.zeros((K, p, p)), np.zeros((K, p))
    theta, reference = learner.theta.copy(), np.zeros((K, d))
    has_reference, since = np.zeros(K, dtype=bool), np.zeros(K, dtype=int)
    diagonal = learner._diagonal_of_factor()
    policy, env = Policy(learner, learner.controller), generators([41, 42, 43])
    s, updates, pending = np.zeros(K), 0, None
    for t in range(300):
        u = policy.act(s[:, None])
        if pending is not None:  # the transition t − 1 → t, processed in this act()
            features, r = pending
            next_features = np.concatenate([learner._state_features(s[:, None]), np.zeros((K, d))], axis=1)
            for k in range(K):
                z[k] = h["lstd_lambda"] * z[k] + features[k]
                A[k] = A[k] + np.outer(z[k], features[k] - h["discount"] * next_features[k])
                b[k] = b[k] + z[k] * r[k]
                g = np.linalg.solve(A[k] + h["critic_ridge"] * np.eye(p), b[k])[m:]
                since[k] += 1
                check = since[k] % h["check_interval"] == 0
                norm = np.linalg.norm(g) * np.linalg.norm(reference[k])
                agree = bool(check and has_reference[k] and norm > 0 and
                             g @ reference[k] / norm >= np.cos(np.radians(h["angle_tolerance_deg"])))
                update = agree or since[k] >= h["max_steps_between_updates"]
                if check:
                    reference[k] = g
                has_reference[k] = (has_reference[k] or check) and not update
                if update:
                    theta[k] = theta[k] + h["alpha"] * g
                    theta[k, diagonal] = np.maximum(theta[k, diagonal], h["min_std"])
                    z[k], A[k], b[k], since[k] = h["forgetting"] * z[k], h["forgetting"] * A[k], h["forgetting"] * b[k], 0
                    updates += 1
            np.testing.assert_allclose(learner.theta, theta, rtol=1e-9, atol=1e-12, err_msg=f"step {t}")
        noise = np.array([lqr.NOISE_STD * g.standard_normal() for g in env])
        features = learner.pending_features.copy()
        s, r = lqr.step(s, u[:, 0], noise)
        policy.learn(r)
        pending = (features, r)
    assert updates > 3 * K  # the rule fired, by agreement and by the step limit, in every trial
