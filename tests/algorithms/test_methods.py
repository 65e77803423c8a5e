"""The leaderboard's episodic methods: they solve what they must, batch and checkpoint bit for bit,
draw only from the trials' Generators and refuse bad hyper-parameters in one line."""

import copy
import json
import os

import numpy as np
import pytest

import npgpe
from npgpe.algorithms import DivergedError, make_learner
from npgpe.algorithms import EPISODIC_LEARNERS as NAMES, nes_utilities
from tasks import lqr
from test_learners import run_lqr  # the LQR driven by its pure step function, as for the paper's learners
from npgpe.training import controller_for
import tasks


def generators(seeds):
    return [np.random.default_rng(seed) for seed in seeds]


class ParameterSpace:
    """A stand-in controller of n parameters: the methods only need n_params (they never call ψ)."""

    n_controls, n_state = 1, 1

    def __init__(self, n):
        self.n_params = n


def closed_form_average_reward(w):
    """Mean reward per step of u = w s on the untruncated LQR: −(1 + w²) σ_δ² / (1 − (1 + w)²)."""
    a = 1.0 + np.asarray(w)
    return np.where(np.abs(a) < 1, -(1 + np.asarray(w) ** 2) * lqr.NOISE_STD ** 2 / (1 - a * a), -np.inf)


def run_quadratic(learner, target, steps):
    """r = −‖w̃ − target‖², fed through ask/tell directly."""
    for _ in range(steps):
        w = learner.ask()
        learner.tell(-((w - target) ** 2).sum(axis=1))


# ----------------------------------------------------------------------------- what they must solve

# FD's regression leaves a bias of the order of its perturbation; ARS's fixed ν and top-b selection a
# floor of the order of its step size (α = 0.02)
QUADRATIC_TOLERANCE = {"fd": 0.02, "ars": 0.05}


@pytest.mark.parametrize("name", NAMES)
def test_each_method_finds_the_optimum_of_a_quadratic_in_parameter_space(name):
    target = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    hparams = {"perturbation_std": 0.01, "step_size": 0.2} if name == "fd" else {}
    learner = make_learner(name, ParameterSpace(5), generators([4, 5]), horizon=2, **hparams)
    run_quadratic(learner, target, 4000)
    assert np.all(learner.generations > 100)
    assert np.abs(learner.mean_params - target).max() < QUADRATIC_TOLERANCE.get(name, 1e-3)


@pytest.mark.parametrize("name", NAMES)
def test_each_method_reaches_the_lqr_optimum_within_five_percent(name):
    """Generic defaults (H = 100), 20 000 steps, five trials: the median trial's final mean gain w
    has a closed-form average reward within 5 % of that of the Riccati gain w*(0.9)."""
    learner = make_learner(name, controller_for("lqr"), generators(range(5)), task_defaults=tasks.get("lqr").learner_defaults)
    run_lqr(learner, generators(range(100, 105)), 20_000)
    shortfall = closed_form_average_reward(learner.mean_params[:, 0]) / closed_form_average_reward(lqr.riccati_gain(0.9)) - 1
    assert np.median(shortfall) <= 0.05, learner.mean_params[:, 0]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("s", [10.0, 0.1])
def test_scaling_the_parameter_space_scales_every_candidate(name, s):
    """With the hyper-parameters of ``scale_powers`` multiplied by s^power and the fitness read at w/s,
    each candidate is s times the unscaled one (what tools/leaderboard_pilot.py relies on)."""
    from npgpe.training import default_hparams
    from npgpe.algorithms import learner_class

    powers = learner_class(name).scale_powers
    target = np.array([-1.0, 0.5, 2.0])
    runs = []
    for scale in (1.0, s):
        hparams = {key: default_hparams(name)[key] * scale ** power for key, power in powers.items()}
        learner = make_learner(name, ParameterSpace(3), generators([7, 8]), horizon=3, **hparams)
        asked = []
        for _ in range(600):
            w = learner.ask()
            asked.append(w / scale)
            learner.tell(-((w / scale - target) ** 2).sum(axis=1))
        assert learner.generations.min() > 10
        runs.append(np.array(asked))
    assert np.abs(runs[1] - runs[0]).max() < 1e-8 * np.abs(runs[0]).max(), name


def test_fd_regression_recovers_a_linear_fitness_exactly():
    """For F(w) = c·w + d the regression of Peters & Schaal's eq. (11) is exact: one step is α c."""
    c = np.array([0.3, -1.2, 2.0])
    learner = make_learner("fd", ParameterSpace(3), generators([9]), horizon=3, step_size=0.5)
    for _ in range(learner.population_size * 3):
        learner.tell(learner.ask() @ c + 4.0)
    np.testing.assert_allclose(learner.mean_params[0], 0.5 * c, rtol=1e-12, atol=1e-12)


def test_nes_utilities_are_the_papers_fitness_shaping():
    """λ = 6 by hand: max(0, ln 4 − ln k) for k = 1..6 is (ln 4, ln 2, ln 4/3, 0, 0, 0), normalised, minus 1/6."""
    raw = np.array([np.log(4), np.log(2), np.log(4 / 3), 0, 0, 0])
    np.testing.assert_allclose(nes_utilities(6), raw / raw.sum() - 1 / 6, rtol=1e-14)
    assert abs(nes_utilities(11).sum()) < 1e-14


def test_candidates_are_held_for_horizon_steps_and_scored_by_their_mean_reward():
    learner = make_learner("snes", ParameterSpace(2), generators([0]), horizon=3)
    asked = []
    for t in range(3 * learner.population_size):
        asked.append(learner.ask())
        learner.tell(np.array([float(t)]))
    asked = np.array(asked)[:, 0]
    for j in range(learner.population_size):
        assert np.all(asked[3 * j:3 * j + 3] == asked[3 * j])
    assert len({tuple(a) for a in asked}) == learner.population_size and learner.generations[0] == 1
    # fitness of candidate j: mean of t = 3j, 3j + 1, 3j + 2 = 3j + 1; the last is best, so μ moves toward it
    assert np.dot(learner.mean_params[0], asked[-1]) > 0


# ----------------------------------------------------------------------------- batching, state, randomness

@pytest.mark.parametrize("name", NAMES)
def test_batched_trials_equal_single_trial_runs_bit_for_bit(name):
    seeds, env_seeds = [11, 12, 13], [21, 22, 23]
    controller = controller_for("lqr")
    batched = make_learner(name, controller, generators(seeds), task_defaults=tasks.get("lqr").learner_defaults, horizon=10)
    batched_rewards, _ = run_lqr(batched, generators(env_seeds), 1000)
    assert not np.array_equal(batched.mean_params[0], batched.mean_params[1])
    for k, (seed, env_seed) in enumerate(zip(seeds, env_seeds)):
        single = make_learner(name, controller, generators([seed]), task_defaults=tasks.get("lqr").learner_defaults, horizon=10)
        rewards, _ = run_lqr(single, generators([env_seed]), 1000)
        assert np.array_equal(rewards[:, 0], batched_rewards[:, k])
        assert np.array_equal(single.mean_params[0], batched.mean_params[k])
        assert np.array_equal(single.exploration_scale()[0], batched.exploration_scale()[k])
        assert np.array_equal(single.theta[0], batched.theta[k])


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_round_trip_continues_bit_for_bit(name):
    """Saved mid-generation and mid-candidate (H = 7 does not divide 250)."""
    controller = controller_for("lqr")
    learner_rngs, env_rngs = generators([1, 2]), generators([3, 4])
    learner = make_learner(name, controller, learner_rngs, task_defaults=tasks.get("lqr").learner_defaults, horizon=7)
    _, s = run_lqr(learner, env_rngs, 250)
    saved = learner.state_dict()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in saved.values())
    assert np.all(0 < saved["held"]) and np.all(0 < saved["candidate"])
    saved_rngs = copy.deepcopy(learner_rngs), copy.deepcopy(env_rngs)
    reference, _ = run_lqr(learner, env_rngs, 400, state=s.copy())

    restored = make_learner(name, controller, saved_rngs[0], task_defaults=tasks.get("lqr").learner_defaults, horizon=7)
    restored.load_state_dict(saved)
    continued, _ = run_lqr(restored, saved_rngs[1], 400, state=s.copy())
    assert np.array_equal(reference, continued)
    for key, value in learner.state_dict().items():
        if key not in ("strategy", "strategy_length"):  # a pickle's bytes depend on its objects' sharing
            assert np.array_equal(restored.state_dict()[key], value), key
    for original, copied in zip(getattr(learner, "strategies", []), getattr(restored, "strategies", [])):
        for array in ("mean", "sigma", "pc", "sm.variances", "adapt_sigma.ps", "countiter", "countevals"):
            path = array.split(".")
            a, b = original, copied
            for attribute in path:
                a, b = getattr(a, attribute), getattr(b, attribute)
            assert np.array_equal(a, b), array
    with pytest.raises(ValueError, match="candidates"):
        restored.load_state_dict({**saved, "candidates": np.zeros((5, 1))})


@pytest.mark.parametrize("name", ["cma-es", "sep-cma-es"])
def test_pycma_at_its_tpa_dimension_checkpoints_and_continues_bit_for_bit(name):
    """From n = 300 (pycma's TPA_dimension; Ant has 840) pycma adapts σ by TPA, not CSA: its state
    must be plain state as well, and a resume from it must continue the same run."""
    n, learner_rngs = 300, generators([1])
    learner = make_learner(name, ParameterSpace(n), learner_rngs, horizon=1)
    run_quadratic(learner, np.ones(n), 70)  # mid-generation: λ = 21
    assert type(learner.strategies[0].adapt_sigma).__name__ == "CMAAdaptSigmaTPA"
    saved, saved_rngs = learner.state_dict(), copy.deepcopy(learner_rngs)
    run_quadratic(learner, np.ones(n), 100)
    restored = make_learner(name, ParameterSpace(n), saved_rngs, horizon=1)
    restored.load_state_dict(saved)
    run_quadratic(restored, np.ones(n), 100)
    assert np.array_equal(learner.ask(), restored.ask())
    assert learner.strategies[0].sigma == restored.strategies[0].sigma


@pytest.mark.parametrize("name", ["cma-es", "sep-cma-es"])
def test_pycma_with_a_population_of_33_or_more_checkpoints_and_continues_bit_for_bit(name):
    """From λ = 33 pycma keeps no archive of its solutions (another class holds its place): the
    Swimmer tuning's λ = 48 cell failed at its first checkpoint before that class was allowed."""
    n, learner_rngs = 4, generators([2])
    learner = make_learner(name, ParameterSpace(n), learner_rngs, horizon=1, population=48)
    assert type(learner.strategies[0].archive).__name__ == "_CMASolutionDict_empty"
    run_quadratic(learner, np.ones(n), 70)  # mid-generation
    saved, saved_rngs = learner.state_dict(), copy.deepcopy(learner_rngs)
    run_quadratic(learner, np.ones(n), 100)
    restored = make_learner(name, ParameterSpace(n), saved_rngs, horizon=1, population=48)
    restored.load_state_dict(saved)
    run_quadratic(restored, np.ones(n), 100)
    assert np.array_equal(learner.ask(), restored.ask())
    assert learner.strategies[0].sigma == restored.strategies[0].sigma


@pytest.mark.parametrize("name", NAMES)
def test_a_run_extended_through_its_checkpoint_equals_the_longer_run(tmp_path, name):
    """The runner's checkpoint of the finished 300-step run, continued to 600 steps, gives the bytes
    of a 600-step run (H = 40: the checkpoint falls inside a generation)."""
    config = {"task": "lqr", "learner": name, "steps": 300, "trials": 2, "seed": 5, "window": 10,
              "hparams": {"horizon": 40}, "greedy_steps": 50}
    npgpe.train(config, tmp_path / "short")
    extended = npgpe.train({**config, "steps": 600}, tmp_path / "short", resume=True)
    reference = npgpe.train({**config, "steps": 600}, tmp_path / "long")
    assert extended["final_mean_params"] == reference["final_mean_params"]
    assert extended["greedy_average_reward_per_trial"] == reference["greedy_average_reward_per_trial"]
    for key in ("window_reward", "param_path", "scale_path"):
        assert np.array_equal(np.asarray(extended["curves"][key]), np.asarray(reference["curves"][key])), key


@pytest.mark.parametrize("name", NAMES)
def test_exploration_scale_is_read_from_theta_as_the_recorder_asks(name):
    """exploration_scale(θ (..., d)) -> (..., n), row by row that of the learner's own θ; and the
    scale shrinks on a quadratic (the distribution adapts, ARS and FD aside: theirs is fixed)."""
    learner = make_learner(name, ParameterSpace(3), generators([1, 2]), horizon=1)
    initial = learner.exploration_scale()
    run_quadratic(learner, np.ones(3), 600)
    current = learner.exploration_scale()
    stacked = learner.exploration_scale(np.stack([learner.theta, learner.theta, learner.theta]))
    assert current.shape == (2, 3) and stacked.shape == (3, 2, 3)
    assert np.array_equal(stacked[1], current) and np.array_equal(learner.exploration_scale(learner.theta[1]), current[1])
    assert np.array_equal(learner.theta[:, :3], learner.mean_params)
    if name in ("ars", "fd"):
        assert np.array_equal(current, initial)
    else:
        assert np.all(current < initial)


@pytest.mark.parametrize("name", NAMES)
def test_no_draw_from_the_global_numpy_random_state(name):
    state = np.random.get_state()
    learner = make_learner(name, controller_for("lqr"), generators([3]), task_defaults=tasks.get("lqr").learner_defaults, horizon=5)
    run_lqr(learner, generators([4]), 300)
    after = np.random.get_state()
    assert all(np.array_equal(a, b) for a, b in zip(state, after))


# ----------------------------------------------------------------------------- errors

@pytest.mark.parametrize("name, hparams, match", [
    ("ars", {"directions": 4, "top_directions": 5}, "ars: hyper-parameter top_directions = 5 must not exceed directions = 4"),
    ("ars", {"noise": 0.0}, r"ars: hyper-parameter noise = 0.0 must lie in \(0.0"),
    ("pgpe", {"pairs": 0}, "pgpe: hyper-parameter pairs = 0 must lie in"),
    ("cma-es", {"population": 1}, "cma-es: hyper-parameter population must be 0 .* or ≥ 2, got 1"),
    ("sep-cma-es", {"horizon": 2.5}, "sep-cma-es: hyper-parameter horizon must be an integer, got 2.5"),
    ("snes", {"population": 1}, "snes: hyper-parameter population must be 0"),
    ("xnes", {"shape_rate": -1.0}, "xnes: hyper-parameter shape_rate = -1.0 must lie in"),
    ("fd", {"perturbations": 1}, r"fd: hyper-parameter perturbations must be 0 \(2n \+ 1\) or ≥ 2, got 1"),
    ("fd", {"alpha": 0.1}, "fd: unknown hyper-parameter"),
])
def test_bad_hyper_parameters_are_one_line_errors(name, hparams, match):
    with pytest.raises(ValueError, match=match) as error:
        make_learner(name, controller_for("lqr"), generators([0]), task_defaults=tasks.get("lqr").learner_defaults, **hparams)
    assert "\n" not in str(error.value)


def test_bad_hyper_parameter_on_the_command_line_exits_2_with_one_line(tmp_path, capsys):
    from npgpe.cli import main

    assert main(["train", "--task", "lqr", "--learner", "ars", "--steps", "50", "--quiet", "--out",
                 str(tmp_path / "run"), "--set", "top_directions=9"]) == 2
    err = capsys.readouterr().err.strip()
    assert "top_directions = 9 must not exceed directions = 4" in err and "\n" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("name", NAMES)
def test_non_finite_reward_raises_diverged_error_and_changes_nothing(name):
    learner = make_learner(name, controller_for("lqr"), generators(range(3)), task_defaults=tasks.get("lqr").learner_defaults, horizon=3)
    run_lqr(learner, generators([7, 8, 9]), 20)
    learner.ask()
    before = learner.state_dict()
    with pytest.raises(DivergedError, match=rf"{name}: reward of trial 1"):
        learner.tell(np.array([-1.0, np.nan, -1.0]))
    for key, value in before.items():
        assert np.array_equal(learner.state_dict()[key], value), key
    with pytest.raises(ValueError, match=r"tell\(\) needs a preceding ask\(\)"):
        make_learner(name, controller_for("lqr"), generators([0]), task_defaults=tasks.get("lqr").learner_defaults).tell(np.zeros(1))


# ----------------------------------------------------------------------------- the command line

@pytest.mark.heavy
def test_a_method_trains_on_the_crawler_through_the_command_line(tmp_path):
    from npgpe.cli import main

    out = tmp_path / "cma"
    assert main(["train", "--task", "crawler", "--learner", "cma-es", "--steps", "60", "--trials", "2", "--quiet",
                 "--out", str(out), "--set", "horizon=5", "--greedy-steps", "10", "--record"]) == 0
    assert (out / "run.rrd").stat().st_size > 0
    result = json.loads((out / "result.json").read_text())
    assert result["hparams"]["horizon"] == 5 and len(result["final_mean_params"][0]) == 6
    assert result["final_mean_params"][0] != [0.0] * 6  # 60 steps = 12 candidates: one generation of λ = 9 told


@pytest.mark.parametrize("name", ["cma-es", "xnes"])
def test_the_same_run_for_any_number_of_workers(name):
    config = {"task": "lqr", "learner": name, "steps": 400, "trials": 3, "seed": 2, "hparams": {"horizon": 20},
              "greedy_steps": 50}
    one, two = npgpe.train({**config, "workers": 1}), npgpe.train({**config, "workers": 2})
    assert one["final_mean_params"] == two["final_mean_params"]
    assert one["greedy_average_reward_per_trial"] == two["greedy_average_reward_per_trial"]


@pytest.mark.parametrize("name", ["cma-es", "sep-cma-es"])
def test_a_pickled_pycma_strategy_has_the_same_bytes_for_the_same_run(name):
    """No wall-clock timer or working directory in the checkpointed strategy."""
    states = []
    for _ in range(2):
        learner = make_learner(name, ParameterSpace(4), generators([1, 2]), horizon=3)
        run_quadratic(learner, np.ones(4), 200)
        states.append(learner.state_dict())
    assert np.array_equal(states[0]["strategy"], states[1]["strategy"]) and states[0]["strategy"].dtype == np.uint8
    assert os.getcwd().encode() not in states[0]["strategy"].tobytes()  # pycma's logger holds it; removed


@pytest.mark.parametrize("name", ["snes", "xnes"])
def test_nes_mean_step_is_npgpes_natural_gradient_weighted_by_rank_utilities(name):
    """F_θ⁻¹ ∇_w log N(w̃; w, Σ) = w̃ − w (the w part of eq. (5)'s g), so a NES generation moves the mean by
    η_μ Σ_j u_(rank j) (w̃_j − w): computed here from the asked candidates and the utilities alone."""
    learner = make_learner(name, ParameterSpace(4), generators([3]), horizon=1, mean_rate=0.7)
    fitness_of = np.random.default_rng(5).standard_normal(learner.population_size * 2)
    for generation in range(2):
        mean = learner.mean_params[0].copy()
        asked, fitness = [], fitness_of[generation * learner.population_size:][:learner.population_size]
        for f in fitness:
            asked.append(learner.ask()[0])
            learner.tell(np.array([f]))
        ranks = np.argsort(np.argsort(-fitness))  # 0 = best
        expected = mean + 0.7 * (nes_utilities(len(fitness))[ranks][:, None] * (np.array(asked) - mean)).sum(axis=0)
        np.testing.assert_allclose(learner.mean_params[0], expected, rtol=1e-12, atol=1e-12)
