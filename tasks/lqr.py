"""The paper's 1-D linear quadratic regulator (section 4.2) as a continuing dm_env task.

s_{t+1} = s_t + u_t + δ, δ ~ N(0, 0.5²), r_t = −s_t² − u_t². The state and the executed action are
truncated to [−4, 4]. The task never terminates (discount 1 at every step); an optional
``time_limit`` in ``environment_kwargs`` ends an episode by truncation only.

``step`` is the pure, vectorised dynamics shared by the dm_env environment and batched runners.
"""

from __future__ import annotations

import math

import dm_env
import numpy as np
from dm_env import specs

NOISE_STD = 0.5
BOUND = 4.0
DEFAULT_BETA = 0.9

# Mean reward per step under u = w* s with w* = riccati_gain(0.9), from
# empirical_optimum(n_chains=1000, n_steps=10_000, burn_in=200, seed=0): 1000 chains started at the
# stationary law's centre s = 0, the first 200 steps discarded, 9.8 million rewards averaged
# (standard error ≈ 2.2e-4, correlation within a chain included). The closed form without
# truncation, −(1 + w*²) NOISE_STD² / (1 − (1 + w*)²) = −0.40520, lies two standard errors away.
EMPIRICAL_OPTIMUM = -0.404773


def step(s, u, noise):
    """One transition of K regulators: (s_{t+1}, r_t) for states s, chosen actions u and noise δ.

    Shapes (K,) or (K, 1), all alike; u is truncated to [−BOUND, BOUND] before it acts and before
    it is charged, and s_{t+1} is truncated to the same range.
    """
    s = np.asarray(s, dtype=float)
    executed = np.clip(np.asarray(u, dtype=float), -BOUND, BOUND)
    reward = -s * s - executed * executed
    s_next = np.clip(s + executed + np.asarray(noise, dtype=float), -BOUND, BOUND)
    return s_next, reward


def riccati_gain(beta: float = DEFAULT_BETA) -> float:
    """w* = 2/(1 + 2β + √(4β² + 1)) − 1: the optimal gain of the β-discounted untruncated problem."""
    return 2.0 / (1.0 + 2.0 * beta + math.sqrt(4.0 * beta * beta + 1.0)) - 1.0


def empirical_optimum(gain: float | None = None, n_chains: int = 1000, n_steps: int = 10_000,
                      burn_in: int = 200, seed: int = 0) -> float:
    """Mean reward per step of u = gain · s (default w*), from ``n_chains`` chains of ``n_steps`` steps.

    The chains start at s = 0 and the first ``burn_in`` rewards of each are discarded.
    """
    gain = riccati_gain() if gain is None else float(gain)
    rng = np.random.default_rng(seed)
    s = np.zeros(n_chains)
    total = 0.0
    for t in range(n_steps):
        s, reward = step(s, gain * s, NOISE_STD * rng.standard_normal(n_chains))
        if t >= burn_in:
            total += reward.sum()
    return total / (n_chains * (n_steps - burn_in))


class Regulator(dm_env.Environment):
    """The LQR as a dm_env environment: observation {"state": (1,)}, action (1,)."""

    def __init__(self, random=None, initial_state: float | None = 0.0, time_limit: float = math.inf):
        if isinstance(random, (np.random.Generator, np.random.RandomState)):
            self._rng = random
        elif random is None or isinstance(random, (int, np.integer)):
            self._rng = np.random.default_rng(random)
        else:
            raise ValueError(f"random must be None, an int seed or a numpy Generator, got {type(random).__name__}")
        if initial_state is not None:
            initial_state = float(initial_state)
            if not (-BOUND <= initial_state <= BOUND):
                raise ValueError(f"initial_state must lie in [{-BOUND}, {BOUND}], got {initial_state}")
        self._initial_state = initial_state
        time_limit = float(time_limit)
        if not time_limit > 0:
            raise ValueError(f"time_limit must be positive, got {time_limit}")
        self._time_limit = time_limit
        self._state = 0.0
        self._t = 0
        self._reset_next = True

    @property
    def state(self) -> float:
        return self._state

    def reset(self) -> dm_env.TimeStep:
        if self._initial_state is None:
            self._state = float(np.clip(NOISE_STD * self._rng.standard_normal(), -BOUND, BOUND))
        else:
            self._state = self._initial_state
        self._t = 0
        self._reset_next = False
        return dm_env.restart(self._observation())

    def step(self, action) -> dm_env.TimeStep:
        if self._reset_next:
            return self.reset()
        action = np.asarray(action, dtype=float)
        if action.shape != (1,):
            raise ValueError(f"action must have shape (1,), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        noise = NOISE_STD * self._rng.standard_normal()
        s_next, reward = step(self._state, action[0], noise)
        self._state = float(s_next)
        self._t += 1
        if self._t >= self._time_limit:
            self._reset_next = True
            return dm_env.truncation(float(reward), self._observation())
        return dm_env.transition(float(reward), self._observation(), discount=1.0)

    def _observation(self) -> dict[str, np.ndarray]:
        return {"state": np.array([self._state])}

    def observation_spec(self):
        """s ∈ [−4, 4]: the state is truncated to that range after every transition."""
        return {"state": specs.BoundedArray((1,), np.float64, -BOUND, BOUND, name="state")}

    def action_spec(self):
        """u ∈ ℝ; values outside [−4, 4] are truncated, not rejected."""
        return specs.BoundedArray((1,), np.float64, -BOUND, BOUND, name="control")

    def reward_spec(self):
        return specs.Array((), np.float64, name="reward")

    def discount_spec(self):
        return specs.BoundedArray((), np.float64, 0.0, 1.0, name="discount")


def regulate(random=None, initial_state: float | None = 0.0, time_limit: float = math.inf,
             environment_kwargs=None) -> Regulator:
    """The regulation task; ``initial_state`` None draws s₀ ~ N(0, 0.5²) (truncated) at each reset.

    ``time_limit``: steps per episode (default ∞: one endless episode); ``environment_kwargs`` may
    hold it too, as in earlier versions.
    """
    environment_kwargs = dict(environment_kwargs or {})
    unknown = set(environment_kwargs) - {"time_limit"}
    if unknown:
        raise ValueError(f"unknown environment_kwargs for lqr: {', '.join(sorted(unknown))}")
    time_limit = environment_kwargs.get("time_limit", time_limit)
    return Regulator(random=random, initial_state=initial_state, time_limit=time_limit)


class LQRTrials:
    """K regulators stepped together: :class:`Regulator`'s step, bit for bit, for each trial.

    ``rngs[k]`` draws trial k's noise δ (and s₀ when ``initial_state`` is None) exactly as
    ``Regulator(random=rngs[k])`` does. After ``time_limit`` steps every trial starts over (the
    caller's ``reset()`` on LAST, the dm_env loop).
    """

    model = None
    joint_names = ["s"]

    def __init__(self, rngs: list[np.random.Generator], initial_state: float | None = 0.0,
                 time_limit: float = math.inf):
        self.rngs = list(rngs)
        self.initial_state = initial_state
        self.time_limit = float(time_limit)
        self.t = 0
        self.reset()

    def reset(self) -> None:
        if self.initial_state is None:
            self.state = np.array([np.clip(NOISE_STD * rng.standard_normal(), -BOUND, BOUND) for rng in self.rngs])
        else:
            self.state = np.full(len(self.rngs), float(self.initial_state))
        self.commands = np.zeros((len(self.rngs), 1))
        self.episode_steps = 0

    def observe(self) -> np.ndarray:
        return self.state[:, None].copy()

    def step(self, u: np.ndarray) -> np.ndarray:
        noise = np.array([NOISE_STD * rng.standard_normal() for rng in self.rngs])
        executed = np.clip(u[:, 0], -BOUND, BOUND)
        self.state, reward = step(self.state, u[:, 0], noise)
        self.commands = executed[:, None]
        self.t += 1
        self.episode_steps += 1
        if self.episode_steps >= self.time_limit:
            self.reset()
        return reward

    def check_valid(self) -> None:
        """The regulator's state is always valid (truncated to [−4, 4])."""
        return None

    @property
    def sim_time(self) -> float:
        return float(self.t)

    def joint_angles(self) -> np.ndarray:
        return self.state[:, None]

    def body_poses(self, trials):
        return None, None

    def get_state(self) -> dict[str, np.ndarray]:
        return {"state": self.state, "commands": self.commands, "t": np.array(self.t),
                "episode_steps": np.array(self.episode_steps)}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        if np.shape(state["state"]) != self.state.shape:
            raise ValueError(f"state must have shape {self.state.shape}, got {np.shape(state['state'])}")
        self.state = np.array(state["state"], dtype=float)
        self.commands = np.array(state["commands"], dtype=float)
        self.t = int(state["t"])
        self.episode_steps = int(state["episode_steps"])


def _initial_state_option(value):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not -BOUND <= value <= BOUND:
        raise ValueError(f"task option initial_state must be null or a number in [{-BOUND}, {BOUND}], got {value!r}")
    return float(value)


import tasks  # noqa: E402  (the registry; tasks/__init__ imports this module after defining it)

SPEC = tasks.register("lqr", tasks.TaskSpec(
    environment=regulate, trials=LQRTrials, controller=("linear", {"n_state": 1, "n_controls": 1}),
    # Step sizes: the sweep described in docs/DESIGN.md ("Online learners") (10 seeds × 20 000 steps from w₀ = 0).
    learner_defaults={"npg-w": {"alpha": 2e-3}, "npg-w-bounded": {"alpha": 2e-3}, "npg-w-diag": {"alpha": 2e-3}, "npg-w-lowrank": {"alpha": 2e-3}, "vpg-w": {"alpha": 3e-5},
                      "npg-u": {"alpha": 1e-3}, "vpg-u": {"alpha": 3e-5}, "nac-u": {"alpha": 0.05}},
    options={"initial_state": tasks.Option(0.0, _initial_state_option, "s₀ (null: drawn from N(0, 0.5²))"),
             "time_limit": tasks.Option(math.inf, tasks.positive_or_inf("time_limit"),
                                        "steps per episode (inf: one continuing episode)")},
    greedy_steps=2000, reference={"empirical_optimum": EMPIRICAL_OPTIMUM}, reward_unit="reward per step",
    control_period=None, task_name="regulate", gym_id="LQR-v0",
    description="the paper's 1-D linear quadratic regulator (section 4.2)"))
