"""Gymnasium environments as tasks (tasks/gym.py): the batched trials against gymnasium's own
environments stepped one by one, the episodic protocol of the loop, the state normaliser, the
``gym:`` adapter with a user's environment, and ARS learning on Swimmer."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import npgpe
import tasks
from npgpe.algorithms import make_learner
from npgpe.controllers import Linear
from npgpe.training.normaliser import StateNormaliser

SUITE = ["swimmer", "hopper", "halfcheetah", "walker2d", "ant", "humanoid"]
SIZES = {"swimmer": (8, 2), "hopper": (11, 3), "halfcheetah": (17, 6), "walker2d": (17, 6), "ant": (105, 8),
         "humanoid": (348, 17)}
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # Ant's XML: settotalmass


@pytest.mark.parametrize("name", SUITE)
def test_suite_tasks_are_gymnasium_v5_with_their_sizes(name):
    spec = tasks.get(name)
    assert spec.gymnasium_id == tasks.gym.SUITE[name] and spec.gymnasium_id.endswith("-v5")
    assert spec.episodic and spec.max_episode_steps == 1000
    n_obs, n_act = SIZES[name]
    assert spec.controller == ("linear", {"n_state": n_obs, "n_controls": n_act})


@pytest.mark.parametrize("name", SUITE)
def test_batched_trials_equal_gymnasium_environments_stepped_one_by_one(name, clip=True):
    """K = 3 trials against 3 ``gym.make`` environments (their full wrapper chain) reset with the same
    seeds, stepped with the same random actions (clipped to the action space unless ``clip`` is
    false), reset by hand at each termination or truncation: observations, rewards and episode ends
    equal bit for bit, over several episodes."""
    env_id, limit, steps = tasks.gym.SUITE[name], 40, 130
    rngs = [np.random.default_rng(100 + k) for k in range(3)]
    batch = tasks.gym.GymTrials(rngs, env_id, {"max_episode_steps": limit}, clip_actions=clip)
    singles = [gym.make(env_id, max_episode_steps=limit) for _ in range(3)]
    seeds = [int(np.random.default_rng(100 + k).integers(2**31)) for k in range(3)]  # as the trials draw them
    observations = [env.reset(seed=seed)[0] for env, seed in zip(singles, seeds)]
    actions = np.random.default_rng(7)
    low, high = singles[0].action_space.low, singles[0].action_space.high
    ends = 0
    for _ in range(steps):
        assert np.array_equal(batch.observe(), np.stack(observations))
        u = actions.normal(0.0, 1.5, size=(3, len(low)))
        r = batch.step(u)
        for k, env in enumerate(singles):
            o, reward, terminated, truncated, _ = env.step(np.clip(u[k], low, high) if clip else u[k])
            assert r[k] == reward and batch.ended[k] == (terminated or truncated)
            assert batch.terminated[k] == terminated
            observations[k] = env.reset()[0] if terminated or truncated else o
            ends += terminated or truncated
    assert ends >= 9  # every trial went through at least three episodes


@pytest.mark.parametrize("name", ["swimmer", "hopper"])
def test_unclipped_actions_reach_the_environment_as_they_are(name):
    """``clip_actions=False``: the batched trials equal environments stepped with the raw actions
    (σ = 1.5 puts about half of them outside [−1, 1]), and their rewards differ from the clipped
    run's, since the environment's control cost sees the unclipped action."""
    test_batched_trials_equal_gymnasium_environments_stepped_one_by_one(name, clip=False)
    u = np.full((1, 2 if name == "swimmer" else 3), 3.0)
    clipped, raw = (tasks.gym.GymTrials([np.random.default_rng(0)], tasks.gym.SUITE[name], clip_actions=c)
                    for c in (True, False))
    r_clipped, r_raw = clipped.step(u), raw.step(u)
    weight = clipped.envs[0].unwrapped._ctrl_cost_weight  # gymnasium's control cost: weight × Σ a²
    assert np.isclose(r_clipped[0] - r_raw[0], weight * (np.sum(u**2) - u.shape[1]), rtol=1e-9, atol=1e-12)
    assert np.array_equal(clipped.observe(), raw.observe())  # MuJoCo clamps ctrl: the same motion


def test_batched_trials_restore_a_state_bit_for_bit():
    rngs = [np.random.default_rng(k) for k in range(2)]
    batch = tasks.gym.GymTrials(rngs, "Hopper-v5", {"max_episode_steps": 30})
    actions = np.random.default_rng(3).normal(size=(200, 2, 3))
    for u in actions[:50]:
        batch.step(u)
    state = batch.get_state()
    first = [batch.step(u) for u in actions[50:]]
    batch.set_state(state)
    again = [batch.step(u) for u in actions[50:]]
    assert np.array_equal(np.array(first), np.array(again))


# ----------------------------------------------------------------------------- the episodic protocol
def test_online_learner_trace_restarts_at_an_episode_start():
    """After end_episodes, the next step's trace z̃ of those trials is that step's own g_t, while the
    others go on with β z̃ + g_t (checked from the eligibility the learner drew)."""
    controller = Linear(n_state=3, n_controls=2)
    learner = make_learner("npg-w", controller, [np.random.default_rng(k) for k in range(3)])
    for _ in range(4):
        learner.ask()
        learner.tell(np.array([1.0, 0.5, -0.2]))
    ended = np.array([True, False, True])
    learner.end_episodes(ended)
    before = learner.trace.copy()
    learner.ask()
    g = learner.eligibility.copy()
    learner.tell(np.array([0.3, 0.3, 0.3]))
    assert np.array_equal(learner.trace[ended], g[ended])
    assert np.allclose(learner.trace[~ended], learner.beta * before[~ended] + g[~ended], rtol=0, atol=1e-15)


def test_nac_does_not_bootstrap_across_an_episode_end_and_restarts_its_critic_trace():
    """LSTD-Q(λ)'s transition into an episode's end: A ← A + z φ̂ᵀ (φ̃ = 0) for the trial that ended,
    A ← A + z (φ̂ − γ φ̃)ᵀ for the other; the ended trial's trace z is 0 afterwards."""
    controller = Linear(n_state=2, n_controls=1)
    learner = make_learner("nac-u", controller, [np.random.default_rng(k) for k in range(2)], forgetting=1.0,
                           state_basis="linear")
    states = np.random.default_rng(1).normal(size=(6, 2, 2))
    for s in states[:4]:
        learner.act(s)
        learner.learn(np.array([1.0, 1.0]))
    ended = np.array([True, False])
    learner.end_episodes(ended)
    features, trace, matrix = learner.pending_features.copy(), learner.critic_trace.copy(), learner.critic_matrix.copy()
    learner.act(states[4])  # processes the transition t → t + 1
    h = learner.hparams
    z = h["lstd_lambda"] * trace + features
    next_features = np.concatenate([states[4], np.ones((2, 1)), np.zeros((2, features.shape[1] - 3))], axis=1)
    assert np.allclose(learner.critic_matrix[0], matrix[0] + np.outer(z[0], features[0]), rtol=1e-12, atol=1e-12)
    assert np.allclose(learner.critic_matrix[1], matrix[1] + np.outer(z[1], features[1] - h["discount"] * next_features[1]),
                       rtol=1e-12, atol=1e-12)
    assert np.all(learner.critic_trace[0] == 0.0) and np.allclose(learner.critic_trace[1], z[1])


def test_episodic_methods_score_each_candidate_by_one_whole_episode():
    """ARS on a gymnasium task: each candidate is held until its episode ends; a generation of 2N
    candidates spends exactly the steps of its 2N episodes (variable lengths), and the fitness of a
    candidate is its episode's return minus shift × length."""
    controller = Linear(n_state=3, n_controls=1)
    learner = make_learner("ars", controller, [np.random.default_rng(0)], directions=2, top_directions=2, shift=0.5)
    learner.episodic = True
    lengths, returns = [3, 5, 2, 4], []
    for length in lengths:
        total = 0.0
        for t in range(length):
            learner.ask()
            r = float(t + 1)
            learner.tell(np.array([r]))
            total += r - 0.5
        returns.append(total)
        if len(returns) < 4:
            assert np.isclose(learner.score_sums[0, len(returns) - 1], total)
        learner.end_episodes(np.array([True]))
    assert int(learner.generations[0]) == 1 and int(learner.steps[0]) == sum(lengths)


def test_normaliser_matches_a_hand_computation():
    rng = np.random.default_rng(5)
    states = rng.normal(3.0, 2.0, size=(50, 2, 4))
    states[:, :, 3] = 7.0  # a constant entry: zero variance
    normaliser = StateNormaliser(2, 4)
    normaliser.update(states[0])
    assert np.allclose(normaliser.std[:, :3], np.abs(states[0][:, :3]))  # ARS's running stat at n = 1: √(μ²)
    for s in states[1:]:
        normaliser.update(s)
    mean, std = states.mean(axis=0), states.std(axis=0, ddof=1)
    assert np.allclose(normaliser.mean, mean, rtol=1e-12)
    assert np.allclose(normaliser.std[:, :3], std[:, :3], rtol=1e-12)
    out = normaliser(states[-1])
    assert np.allclose(out[:, :3], (states[-1][:, :3] - mean[:, :3]) / (std[:, :3] + 1e-8), rtol=1e-12)
    assert np.all(out[:, 3] == 0.0)  # σ < 1e-7 → inf → 0


# ----------------------------------------------------------------------------- runs
def test_a_suite_run_reports_returns_and_its_greedy_score_replays(tmp_path):
    """Training episodes' returns in the curve, the greedy return over 10 evaluation episodes; the run
    directory holds the frozen normaliser, and load_run + evaluate give the greedy score again."""
    config = {"task": "hopper", "learner": "npg-w", "steps": 1500, "trials": 2, "seed": 3, "window": 250}
    result = npgpe.train(config, tmp_path / "run")
    curve = result["curves"]["window_reward"]
    assert curve.shape == (2, 6) and np.isfinite(curve).any()
    assert result["reward_unit"] == "return per episode"
    run = npgpe.load_run(tmp_path / "run")
    mean, std = run.normaliser
    assert mean.shape == std.shape == (2, 11)
    again = npgpe.evaluate("hopper", run.final_mean_params, run.config.greedy_steps, seed=3, normaliser=run.normaliser)
    assert np.array_equal(again, np.array(result["greedy_average_reward_per_trial"]))
    s = np.random.default_rng(0).normal(size=11)
    expected = Linear(11, 3)(((s - mean[1]) / (std[1] + 1e-8))[None], run.final_mean_params[1][None])[0]
    assert np.array_equal(run.policy(s, trial=1), expected)


@pytest.mark.heavy
@pytest.mark.parametrize("learner", ["npg-w", "nac-u", "ars", "cma-es"])
def test_a_suite_run_resumed_from_its_checkpoint_equals_an_unbroken_run(tmp_path, learner):
    base = {"task": "hopper", "learner": learner, "trials": 2, "seed": 1, "window": 100, "greedy_steps": 0,
            "task_kwargs": {}, "hparams": {"directions": 2, "top_directions": 1} if learner == "ars" else {}}
    whole = npgpe.train({**base, "steps": 1200}, tmp_path / "whole")
    npgpe.train({**base, "steps": 600, "checkpoint_every": 200}, tmp_path / "part")
    extended = npgpe.train({**base, "steps": 1200}, tmp_path / "part", resume=True)
    for key in ("window_reward", "param_path"):
        assert np.array_equal(whole["curves"][key], extended["curves"][key], equal_nan=True), key


# ----------------------------------------------------------------------------- gym:ID
class Drift(gym.Env):
    """A user's environment: x ← x + u, reward −x², ends when |x| > 2 or after 30 steps."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1, 1))
        return np.array([self.x, 1.0]), {}

    def step(self, u):
        self.x += float(u[0])
        return np.array([self.x, 1.0]), -self.x ** 2, abs(self.x) > 2, False, {}


class Choice(Drift):
    action_space = spaces.Discrete(3)


gym.register("DriftTest-v0", entry_point=Drift, max_episode_steps=30)
gym.register("ChoiceTest-v0", entry_point=Choice, max_episode_steps=30)


@pytest.mark.parametrize("learner", ["npg-w", "npg-u", "nac-u", "ars", "xnes"])
def test_any_gymnasium_environment_with_box_spaces_is_a_task(learner):
    result = npgpe.train({"task": "gym:DriftTest-v0", "learner": learner, "steps": 400, "trials": 2, "seed": 0,
                          "window": 40})
    assert result["task"] == "gym:DriftTest-v0" and np.isfinite(result["greedy_average_reward"])
    assert np.all(np.array(result["greedy_average_reward_per_trial"]) <= 0)


def test_from_gymnasium_passes_arguments_and_refuses_what_does_not_fit():
    spec = tasks.gym.from_gymnasium("Swimmer-v5", max_episode_steps=77)
    assert spec.max_episode_steps == 77
    with pytest.raises(ValueError, match="action space is Discrete"):
        tasks.gym.from_gymnasium("ChoiceTest-v0")
    with pytest.raises(ValueError, match="NoSuchEnv"):
        tasks.get("gym:NoSuchEnv-v0")


def test_the_cli_refuses_a_discrete_environment_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "npgpe.cli", "train", "--task", "gym:CartPole-v1", "--learner",
                           "ars", "--steps", "10", "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1
    assert "Discrete" in done.stderr and "Traceback" not in done.stderr and not (tmp_path / "r").exists()


@pytest.mark.heavy
def test_ars_improves_on_swimmer_within_a_small_budget():
    """ARS with the paper's Swimmer hyper-parameters (V1: no normaliser), 100 000 steps (50 iterations) on one fixed seed:
    the greedy return of the learned W beats the zero policy's on the same evaluation episodes."""
    result = npgpe.train({"task": "swimmer", "learner": "ars", "steps": 100000, "trials": 1, "seed": 11,
                          "task_kwargs": {"normalise": False}, "greedy_steps": 3000})
    zero = npgpe.evaluate("swimmer", np.zeros((1, 16)), 3000, seed=11)
    assert result["greedy_average_reward"] > zero[0] + 10.0, (result["greedy_average_reward"], zero)
    assert json.dumps(result["hparams"]["shift"]) == "0.0"


@pytest.mark.parametrize("task,bodies", [("hopper", {"torso", "thigh", "leg", "foot"}), ("gym:Pendulum-v1", set())])
def test_a_gymnasium_run_records_its_robot_and_curves_to_rrd(tmp_path, task, bodies):
    """The robot drawn from the environment's own MJCF (none without a MuJoCo model), joints,
    commands and rewards, read back from the .rrd file."""
    from rerun.chunk import RrdReader

    npgpe.train({"task": task, "learner": "npg-w", "steps": 200, "trials": 2, "seed": 4, "window": 50,
                 "greedy_steps": 400, "record": True, "workers": 1}, tmp_path / "run")
    paths = {str(chunk.entity_path) for chunk in RrdReader(tmp_path / "run" / "run.rrd").stream()}
    assert {"/trial/0/reward", "/trial/0/joints/angle", "/trial/0/joints/command"} <= paths
    robot = {p.split("/")[4] for p in paths if p.startswith("/trial/0/robot/")}
    assert bodies <= robot and (bodies or not robot)


@pytest.mark.heavy
@pytest.mark.parametrize("learner", npgpe.learner_names(aliases=False))
def test_every_learner_runs_on_a_suite_task(learner):
    """Episodes end in 300 steps of Hopper with every learner; a run ends finite or declared diverged
    (VPG(w)'s untuned step diverges on it at once: a result, reported as such), never a crash."""
    result = npgpe.train({"task": "hopper", "learner": learner, "steps": 300, "trials": 1, "seed": 0,
                          "window": 100, "greedy_steps": 1000})
    greedy = result["greedy_average_reward_per_trial"][0]
    assert result["diverged"] or np.isfinite(greedy)
