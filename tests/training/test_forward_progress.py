"""Forward-progress regression tests: learners improve on their initial controllers, pinned seeds.

Fast (CI): NPG(w) with pinned hyper-parameters (α = 1, σ₀ = 1), K = 16 trials, a pinned budget,
moves the crawler forward: its trial-mean final average reward (last 10 % of the steps, with
exploration) clears a threshold set at about half the measured value, far above the w = 0
controller's (which does not move at all).

Fast, the defaults: NPG(u) with the crawler defaults (the README's main job) learns to crawl in
5000 steps: its exploring policy's final average reward and its greedy controller's speed clear
thresholds set at half the lowest measured over seeds 0-3.

Fast, the long-horizon defaults of NAC(u) and NPG(w) on the crawler: each learns within 8000 steps
(thresholds at half the lowest measured over seeds 0-3).

Heavy: the README run's trial 3 falls to a standstill with the paper's eq. (3) and keeps crawling with
the crawler default's forgetting Fisher (κ = 0.01, docs/FALLS.md).

Slow (``-m slow``): over 10 seeds NPG(u)'s mean final average reward on the crawler exceeds
NPG(w)'s (same budget; the paper claims the opposite, which we do not reproduce), and on the LQR NPG(w) brings the trial-mean gain within 0.05 of the
Riccati gain w* for good in fewer steps than VPG(u).

Rewards are metres per 0.2 s agent step. For scale: the best deterministic controller of this
class found by CMA-ES makes 0.078 m/step (docs/results/crawler_optimum.json).
"""

from __future__ import annotations

import numpy as np
import pytest

from npgpe.training import RunConfig, evaluate, train_all
from tasks.lqr import riccati_gain

# ----------------------------------------------------------------------------- fast: crawler, NPG(w)
FAST_SEED = 0
FAST_TRIALS = 16
FAST_STEPS = 4000
FAST_HPARAMS = {"alpha": 1.0, "init_std": 1.0}  # pinned, so that re-tuning the defaults leaves this test be
# How the thresholds were set (defaults alpha = 1, init_std = 1; K = 16, 4000 steps): NPG(w) on the
# crawler is bimodal per trial -- a few trials find a gait (0.01-0.04 m/step), most settle near 0 -- so
# a small K or a single pinned number is fragile: a floating-point change in the library reshuffles
# which trials succeed. Measured trial-mean final average reward, seeds 0-4: 0.0040 (seed 0, the one
# tested), 0.0023, 0.0041, 0.0010, 0.0048 m/step. The threshold is half the lowest of the five.
# The first learning-curve window (the exploring initial policy) measured -0.0026 .. -0.0038 m/step;
# the smallest gain final - first over the seeds was 0.0050, and its threshold is half of that.
# For scale: w = 0 gives 0 (|r| < 1e-14), the CMA-ES optimum 0.078 m/step.
FAST_FINAL_THRESHOLD = 0.0005
FAST_GAIN_THRESHOLD = 0.0025
# The greedy speed (final mean controller, no exploration) is not pinned: the mean controller of most
# NPG(w) trials sits at a fixed point of the closed loop even where the exploring policy moves, and
# whether a trial's does flips with any floating-point change (docs/RESULTS.md, Fig. 4).


@pytest.fixture(scope="module")
def npgw_crawler():
    config = RunConfig(task="crawler", learner="npg-w", steps=FAST_STEPS, trials=FAST_TRIALS, seed=FAST_SEED,
                       hparams=FAST_HPARAMS, workers=1, greedy_steps=500)
    return train_all(config)


def test_zero_controller_does_not_move():
    """w = 0 holds both servos at mid range: the robot stays put (measured |r| < 1e-14 m/step)."""
    assert abs(evaluate("crawler", np.zeros(6), 500)) < 1e-9


@pytest.mark.heavy
def test_npgw_crawler_moves_forward(npgw_crawler):
    final = npgw_crawler["final_average_reward"]
    assert not npgw_crawler["diverged"]
    assert final.shape == (FAST_TRIALS,)
    assert final.mean() > FAST_FINAL_THRESHOLD, (
        f"trial-mean final average reward {final.mean():.5f} m/step (per trial {np.round(final, 4).tolist()}) "
        f"is below {FAST_FINAL_THRESHOLD}; 0.0040 was measured when the threshold was set")
    first = npgw_crawler["window_reward"][:, 0].mean()  # the exploring initial policy
    assert final.mean() - first > FAST_GAIN_THRESHOLD, f"final {final.mean():.5f} vs first window {first:.5f}"


# ----------------------------------------------------------------------------- fast: crawler, NPG(u) defaults
# Measured with the defaults (α = 0.1, σ₀ = 0.2), K = 8, 5000 steps, seeds 0-3: trial-mean final average
# reward 0.0277, 0.0228, 0.0310, 0.0294 m/step; greedy speed 0.182, 0.151, 0.175, 0.180 m/s (300 steps).
DEFAULTS_FINAL_THRESHOLD = 0.0114  # m/step, half of 0.0228
DEFAULTS_GREEDY_THRESHOLD = 0.075  # m/s, half of 0.151


def test_npgu_with_the_crawler_defaults_learns_to_crawl():
    result = train_all(RunConfig(task="crawler", learner="npg-u", steps=5000, trials=8, seed=0, workers=1, greedy_steps=300))
    final = result["final_average_reward"]
    speed = result["greedy_average_reward"] / 0.2
    assert final.mean() > DEFAULTS_FINAL_THRESHOLD, f"final {final.mean():.4f} m/step, per trial {final.round(4)}"
    assert speed.mean() > DEFAULTS_GREEDY_THRESHOLD, f"greedy {speed.mean():.3f} m/s, per trial {speed.round(3)}"


# ----------------------------------------------------------------------------- fast: crawler, NAC(u) and NPG(w) defaults
# The defaults that hold at long horizons (docs/RESULTS.md, "Defaults that hold at long horizons"; Fig. 4
# at 100 000 steps): NAC(u) α = 15.81, σ₀ = 0.1, critic ridge 0.1; NPG(w) α = 0.1, σ₀ = 1. Measured
# with them, 8000 steps, seeds 0-3: NAC(u) (K = 8) trial-mean final 0.0296, 0.0294, 0.0296, 0.0284 m/step,
# greedy 0.164, 0.141, 0.166, 0.163 m/s (300 steps); NPG(w) (K = 16) final 0.0047, 0.0038, 0.0046, 0.0047,
# final − first window 0.0086, 0.0065, 0.0081, 0.0084 (its greedy controller does not move yet at this
# budget: 20 000 steps give 0.002 m/s, 100 000 give 0.086). Thresholds: half the lowest.
NACU_FINAL_THRESHOLD, NACU_GREEDY_THRESHOLD = 0.0142, 0.070
NPGW_DEFAULTS_FINAL_THRESHOLD, NPGW_DEFAULTS_GAIN_THRESHOLD = 0.0019, 0.0032


@pytest.mark.heavy
def test_nacu_with_the_crawler_defaults_learns_to_crawl():
    result = train_all(RunConfig(task="crawler", learner="nac-u", steps=8000, trials=8, seed=0, workers=1, greedy_steps=300))
    assert result["hparams"]["critic_ridge"] == 0.1  # the ridge that stops the actor's runaway in w
    final = result["final_average_reward"]
    speed = result["greedy_average_reward"] / 0.2
    assert final.mean() > NACU_FINAL_THRESHOLD, f"final {final.mean():.4f} m/step, per trial {final.round(4)}"
    assert speed.mean() > NACU_GREEDY_THRESHOLD, f"greedy {speed.mean():.3f} m/s, per trial {speed.round(3)}"


@pytest.mark.heavy
def test_npgw_with_the_crawler_defaults_moves_forward():
    result = train_all(RunConfig(task="crawler", learner="npg-w", steps=8000, trials=16, seed=0, workers=1, greedy_steps=0))
    assert result["hparams"]["alpha"] == 0.1  # the α that keeps NPG(w) from decaying by 100 000 steps
    final = result["final_average_reward"]
    first = result["window_reward"][:, 0].mean()
    assert final.mean() > NPGW_DEFAULTS_FINAL_THRESHOLD, f"final {final.mean():.4f} m/step, per trial {final.round(4)}"
    assert final.mean() - first > NPGW_DEFAULTS_GAIN_THRESHOLD, f"final {final.mean():.5f} vs first window {first:.5f}"


# ----------------------------------------------------------------------------- slow: crawler, NPG(w) vs NPG(u)
SLOW_CRAWLER_SEEDS = range(100, 110)
SLOW_CRAWLER_TRIALS = 2
SLOW_CRAWLER_STEPS = 8000


@pytest.mark.slow
def test_npgu_beats_npgw_on_crawler_with_the_defaults():
    """The paper's claim (ii), NPG(w) > NPG(u), does not hold on this crawler (docs/RESULTS.md, Fig. 4
    and "The mechanism, isolated"); this pins what we measure instead, so a change that reverses the
    ordering is seen: NPG(u)'s mean final average reward exceeds NPG(w)'s with the defaults."""
    finals = {}
    for agent in ("npg-w", "npg-u"):
        finals[agent] = np.concatenate([
            train_all(RunConfig(task="crawler", learner=agent, steps=SLOW_CRAWLER_STEPS, trials=SLOW_CRAWLER_TRIALS,
                          seed=seed, workers=1, greedy_steps=0))["final_average_reward"]
            for seed in SLOW_CRAWLER_SEEDS])
    w, u = finals["npg-w"].mean(), finals["npg-u"].mean()
    print(f"final average reward, mean of {len(finals['npg-w'])} trials: NPG(w) {w:.5f}, NPG(u) {u:.5f} m/step")
    assert u > w, f"NPG(u) {u:.5f} <= NPG(w) {w:.5f} m/step (mean final average reward, {len(finals['npg-w'])} trials)"


# ----------------------------------------------------------------------------- slow: LQR, NPG(w) vs VPG(u)
SLOW_LQR_SEEDS = range(100, 110)
SLOW_LQR_TRIALS = 10
SLOW_LQR_STEPS = 20_000
GAIN_TOLERANCE = 0.05


def steps_to_gain(result, gain: float, tolerance: float = GAIN_TOLERANCE) -> float:
    """First recorded step from which the trial-mean gain stays within ``tolerance`` of ``gain``; inf if never."""
    mean_gain = result["param_path"][:, :, 0].mean(axis=0)
    outside = np.flatnonzero(np.abs(mean_gain - gain) >= tolerance)
    if outside.size == 0:
        return float(result["steps_axis"][0])
    if outside[-1] == mean_gain.size - 1:
        return float("inf")
    return float(result["steps_axis"][outside[-1] + 1])


def test_steps_to_gain():
    result = {"param_path": np.array([[[0.0], [-0.5], [-0.6], [-0.58]], [[0.0], [-0.7], [-0.6], [-0.6]]]),
              "steps_axis": np.array([10, 20, 30, 40])}
    assert steps_to_gain(result, -0.59) == 20
    result["param_path"][:, -1] = 0.0
    assert steps_to_gain(result, -0.59) == float("inf")


@pytest.mark.slow
def test_npgw_reaches_riccati_gain_before_vpgu():
    w_star = riccati_gain()
    reached = {}
    for agent in ("npg-w", "vpg-u"):
        reached[agent] = np.array([
            steps_to_gain(train_all(RunConfig(task="lqr", learner=agent, steps=SLOW_LQR_STEPS, trials=SLOW_LQR_TRIALS,
                                        seed=seed, workers=1, greedy_steps=0)), w_star)
            for seed in SLOW_LQR_SEEDS])
    w, u = reached["npg-w"], reached["vpg-u"]
    print(f"steps to |mean gain - w*| < {GAIN_TOLERANCE} for good: NPG(w) {w.tolist()}, VPG(u) {u.tolist()}")
    assert np.all(np.isfinite(w)), f"NPG(w) did not reach w* within {SLOW_LQR_STEPS} steps: {w.tolist()}"
    # inf (never within the budget) counts as more than any finite step
    assert np.median(w) < np.median(u) and np.mean(w < u) >= 0.8, f"NPG(w) {w.tolist()} vs VPG(u) {u.tolist()}"


# ----------------------------------------------------------------------------- the README run's fall (docs/FALLS.md)
def _window_rewards_of_one_trial(trial: int, hparams: dict, steps: int, seed: int = 0, trials: int = 4,
                                 window: int = 300) -> np.ndarray:
    from dataclasses import replace

    from npgpe.training import Plan, train_chunk
    config = RunConfig(task="crawler", learner="npg-u", steps=steps, trials=trials, seed=seed, hparams=hparams,
                       workers=1, window=window, greedy_steps=0)  # default: the README run's trials and windows
    plan = replace(Plan.resolve(config), chunks=((trial,),))  # one trial alone, on its own generators
    return np.asarray(train_chunk(plan)["window_reward"])[0]


def _fell(reward: np.ndarray) -> bool:
    """A fall: a window below 0.005 m/step after one above 0.02 (docs/FALLS.md)."""
    above = np.flatnonzero(reward > 0.02)
    return bool(above.size) and bool(np.any(reward[above[0]:] < 0.005))


@pytest.mark.heavy
def test_the_readme_runs_fallen_trial_keeps_its_gait_with_the_forgetting_fisher():
    """Seed 0, trial 3 of the README's run: with the paper's eq. (3) (κ = 0) it crawls at ≈ 0.04 m/step
    and falls to a standstill at 19 500 steps; with the crawler defaults, κ = 0.01 (and the trust region δ = 10,
    which never binds in this run), it keeps crawling."""
    paper = _window_rewards_of_one_trial(3, {"fisher_rate": 0.0, "trust_kl": 0.0}, 21000)
    assert _fell(paper), paper
    default = _window_rewards_of_one_trial(3, {}, 21000)
    assert not _fell(default) and default[-10:].mean() > 0.03, default


@pytest.mark.heavy
def test_a_burst_that_threw_a_held_out_trial_off_its_gait_is_stopped_by_the_trust_region():
    """Seed 2027, trial 64 of 100 (docs/FALLS.md): with κ = 0.01 and no bound a burst of updates (window KL
    43) throws it off its gait at 13 000 steps; with the crawler default δ = 10 it keeps crawling."""
    unbounded = _window_rewards_of_one_trial(64, {"trust_kl": 0.0}, 16000, seed=2027, trials=100, window=1000)
    assert _fell(unbounded), unbounded
    default = _window_rewards_of_one_trial(64, {}, 16000, seed=2027, trials=100, window=1000)
    assert not _fell(default) and default[-3:].mean() > 0.03, default
