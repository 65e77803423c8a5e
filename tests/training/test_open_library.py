"""The open library: registries, ask/tell, one stepping path, and the public training API."""

from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import npgpe
import tasks
from npgpe.algorithms.gpomdp import GPOMDPHparams
from npgpe.algorithms import Hparams, LearnerBase, number, register_learner
from npgpe.training import RunConfig, trial_generators
from npgpe.training import controller_for

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- one stepping path
def _env_and_batch(name: str, options: dict, seeds: list[int]):
    envs = [tasks.load(name, task_kwargs=dict(options, random=np.random.default_rng(s))) for s in seeds]
    batch = tasks.make_trials(name, [np.random.default_rng(s) for s in seeds], options)
    return envs, batch


def _flat(observation) -> np.ndarray:
    return np.concatenate([np.atleast_1d(v) for v in observation.values()])


@pytest.mark.parametrize("name, options, restarts", [
    ("crawler", {}, 0), ("crawler3", {}, 0), ("lqr", {}, 0),
    ("crawler", {"sensor_noise": 0.05, "time_limit": 30.0}, 6),  # noise and episode ends within the 1000 steps
    ("lqr", {"initial_state": None, "time_limit": 250}, 4),
    ("crawler", {"control_period": 0.1}, 0), ("crawler", {"observation": "command"}, 0),
    # 75 steps of 0.4 s per 30 s episode: 13 episodes end within the 1000 steps
    ("crawler", {"control_period": 0.4, "observation": "command", "sensor_noise": 0.05, "time_limit": 30.0}, 13),
    ("crawler3", {"control_period": 0.1, "observation": "command"}, 0),
])
@pytest.mark.heavy
def test_dm_control_environment_and_batched_trials_agree_bit_for_bit(name, options, restarts):
    """1000 steps of the same random actions: the same observations and rewards, in the dm_env loop."""
    seeds = [3, 4]
    envs, batch = _env_and_batch(name, options, seeds)
    steps = [env.reset() for env in envs]
    n_act = envs[0].action_spec().shape[0]
    actions = np.random.default_rng(99).uniform(-0.2, 1.2, size=(1000, len(seeds), n_act))
    ends = 0
    for t in range(1000):
        assert np.array_equal(np.stack([_flat(s.observation) for s in steps]), batch.observe()), t
        rewards = batch.step(actions[t])
        steps = [env.step(a) for env, a in zip(envs, actions[t])]
        assert np.array_equal(np.array([s.reward for s in steps]), rewards), t
        if steps[0].last():
            ends += 1
            assert all(s.last() for s in steps)
            steps = [env.reset() for env in envs]
    assert ends == restarts


def test_task_registry_names_and_errors():
    assert set(tasks.names()) >= {"crawler", "crawler3", "lqr"}
    spec = tasks.get("crawler3")
    assert controller_for("crawler3").n_params == 12 and controller_for("crawler").n_params == 6
    assert spec.options.keys() == tasks.get("crawler").options.keys()
    with pytest.raises(ValueError, match="already registered"):
        tasks.register("crawler", spec)
    with pytest.raises(ValueError, match="unknown task 'walker'; known: crawler"):
        tasks.get("walker")
    with pytest.raises(ValueError, match="sensor_noise"):
        tasks.make_trials("crawler", [np.random.default_rng(0)], {"sensor_noise": -1})


def test_no_code_outside_tasks_names_a_task():
    """Task names appear as string literals only inside tasks/ (docstrings and comments aside)."""
    names = set(tasks.names())
    offenders = []
    for folder in ("npgpe",):
        for path in (ROOT / folder).rglob("*.py"):
            tree = ast.parse(path.read_text())
            docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                          if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
                          and node.body and isinstance(node.body[0], ast.Expr)
                          and isinstance(node.body[0].value, ast.Constant)}
            for node in ast.walk(tree):
                if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                    if node.value in names:
                        offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.value!r}")
    assert offenders == []


def test_a_task_registered_at_run_time_trains(tmp_path):
    """A new task is one spec plus one register call: the LQR with a different name and step size."""
    lqr_spec = tasks.get("lqr")
    name = "lqr-copy-for-test"
    if name not in tasks.names():
        tasks.register(name, tasks.TaskSpec(
            environment=lqr_spec.environment, trials=lqr_spec.trials, controller=lqr_spec.controller,
            learner_defaults={"npg-w": {"alpha": 1e-3}}, options=lqr_spec.options, greedy_steps=100))
    result = npgpe.train({"task": name, "learner": "npgpe", "steps": 300, "trials": 2, "seed": 1}, tmp_path / "run")
    assert result["hparams"]["alpha"] == 1e-3 and result["greedy_steps"] == 100
    reference = npgpe.train({"task": "lqr", "learner": "npgpe", "steps": 300, "trials": 2, "seed": 1,
                             "hparams": {"alpha": 1e-3}, "greedy_steps": 100})
    assert result["final_mean_params"] == reference["final_mean_params"]


# ----------------------------------------------------------------------------- learner registry
@dataclass
class _SignHparams(Hparams):
    alpha: float = number(0.01, 0.0, low_open=True)
    init_std: float = number(0.5, 0.0, low_open=True)


class _SignSearch(LearnerBase):
    """A user's own parameter-based learner: w ← w + α sign(r − b) (w̃ − w), b the previous reward."""

    name = "sign-search-test"
    Hparams = _SignHparams

    def __init__(self, controller, rngs, hparams):
        super().__init__(controller, rngs, hparams)
        self.baseline = np.zeros(self.n_trials)

    def _initial_theta(self):
        return np.zeros(self.n_params)

    def _diagonal_of_factor(self):
        return np.array([], dtype=int)

    def exploration_scale(self, theta=None):
        theta = self.theta if theta is None else theta
        return np.full(theta.shape[:-1] + (1,), self.hparams["init_std"])

    def ask(self):
        self.w_tilde = self.theta + self.hparams["init_std"] * np.stack([g.standard_normal(self.n_params)
                                                                          for g in self.rngs])
        return self.w_tilde

    def tell(self, r):
        self.theta = self.theta + self.hparams["alpha"] * np.sign(r - self.baseline)[:, None] * (self.w_tilde - self.theta)
        self.baseline = np.asarray(r, dtype=float).copy()
        self.steps = self.steps + 1


def test_a_learner_registered_at_run_time_trains_through_train_and_the_cli(tmp_path, capsys):
    if "sign-search-test" not in npgpe.learner_names():
        register_learner("sign-search-test", _SignSearch, {"alpha": 0.02})
    assert npgpe.default_hparams("sign-search-test", "lqr") == {"alpha": 0.02, "init_std": 0.5}
    result = npgpe.train({"task": "lqr", "learner": "sign-search-test", "steps": 500, "trials": 3, "seed": 2},
                         tmp_path / "api")
    # the same loop written out by hand, with the trial streams of seed 2: the runner added nothing
    streams = trial_generators(2, [0, 1, 2], 3)
    controller = controller_for("lqr")
    learner = _SignSearch(controller, streams["learner"], _SignHparams(alpha=0.02))
    batch = tasks.make_trials("lqr", streams["env"])
    for _ in range(500):
        learner.tell(batch.step(controller(controller.state_from_observation(batch.observe()), learner.ask())))
    assert result["final_mean_params"] == learner.theta.tolist() and np.any(learner.theta != 0)
    from npgpe.cli import main

    assert main(["train", "--task", "lqr", "--learner", "sign-search-test", "--steps", "50", "--quiet",
                 "--out", str(tmp_path / "cli"), "--set", "alpha=-1"]) == 2
    assert "sign-search-test: hyper-parameter alpha = -1.0 must lie in (0.0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="already registered"):
        register_learner("sign-search-test", _SignSearch)


def test_register_learner_refuses_what_the_runner_cannot_use():
    class NoHparams:
        def act(self, s): ...
        def learn(self, r): ...

    class NoStepping(LearnerBase):
        Hparams = GPOMDPHparams

    with pytest.raises(ValueError, match="Hparams"):
        register_learner("bad-1", NoHparams)
    with pytest.raises(ValueError, match="ask/tell or act/learn"):
        register_learner("bad-2", NoStepping)
    with pytest.raises(ValueError, match="no_such"):
        register_learner("bad-3", _SignSearch, {"no_such": 1})
    assert not {"bad-1", "bad-2", "bad-3"} & set(npgpe.learner_names())


def test_hparams_are_typed_and_checked():
    hp = npgpe.algorithms.resolve_hparams("nac-u", tasks.get("crawler").learner_defaults, check_interval=7)
    assert isinstance(hp, npgpe.algorithms.nac.NACHparams) and hp.check_interval == 7 and hp.state_basis == "linear"
    with pytest.raises(ValueError, match=r"nac-u: hyper-parameter check_interval must be an integer, got 2.5"):
        npgpe.algorithms.resolve_hparams("nac-u", None, check_interval=2.5)
    with pytest.raises(ValueError, match=r"nac-u: hyper-parameter state_basis must be one of 'quadratic', 'linear'"):
        npgpe.algorithms.resolve_hparams("nac-u", None, state_basis="cubic")


def test_parameter_based_learners_ask_and_tell_without_a_controller_call():
    """ask() gives w̃ (K, n); a black-box controller that the learner never sees consumes it."""
    rngs = trial_generators(5, [0, 1, 2], 3)["learner"]
    learner = npgpe.make_learner("npg-w", controller_for("crawler"), rngs, task_defaults=tasks.get("crawler").learner_defaults)
    learner.controller = None  # the learner must not need it
    w_tilde = learner.ask()
    assert w_tilde.shape == (3, 6)
    theta = learner.theta.copy()
    learner.tell(np.array([0.1, 0.2, 0.3]))
    learner.ask()
    learner.tell(np.array([0.3, 0.2, 0.1]))
    assert not np.array_equal(theta, learner.theta)
    with pytest.raises(ValueError, match="tell\\(\\) needs a preceding ask\\(\\)"):
        learner.tell(np.zeros(3))
    assert not hasattr(learner, "act")


# ----------------------------------------------------------------------------- public training API
def test_train_evaluate_and_load_run_agree(tmp_path):
    config = {"task": "lqr", "learner": "npg-u", "steps": 600, "trials": 3, "seed": 7}
    result = npgpe.train(config, tmp_path / "run")
    run = npgpe.load_run(tmp_path / "run")
    assert run.config == RunConfig(**config)
    assert run.result["final_mean_params"] == result["final_mean_params"]
    np.testing.assert_array_equal(run.final_mean_params, np.array(result["final_mean_params"]))
    np.testing.assert_array_equal(run.curves["window_reward"], result["curves"]["window_reward"])
    greedy = npgpe.evaluate("lqr", run.final_mean_params, run.config.greedy_steps, seed=7)
    assert greedy.tolist() == result["greedy_average_reward_per_trial"]
    w = run.final_mean_params
    np.testing.assert_array_equal(run.policy({"state": np.array([1.5])}, trial=2), w[2] * 1.5)
    with pytest.raises(ValueError, match="trial 3 outside"):
        run.policy(np.array([0.0]), trial=3)
    assert json.loads((tmp_path / "run" / "result.json").read_text())["trial_steps_per_second"] > 0


def test_evaluate_shapes_and_errors():
    single = npgpe.evaluate("crawler", np.zeros(6), 50)
    assert single.shape == () and abs(float(single)) < 1e-9
    assert npgpe.evaluate("crawler3", np.zeros((2, 12)), 20).shape == (2,)
    for bad, match in [(np.zeros(5), r"\(K, 6\)"), (np.full(6, np.nan), "finite")]:
        with pytest.raises(ValueError, match=match):
            npgpe.evaluate("crawler", bad, 10)
    with pytest.raises(ValueError, match="steps"):
        npgpe.evaluate("crawler", np.zeros(6), 0)


def test_load_run_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        npgpe.load_run(tmp_path / "nothing")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "half"))):
        npgpe.load_run(tmp_path / "half")


def test_task_options_are_reachable_with_set(tmp_path):
    from npgpe.cli import main

    out = tmp_path / "noisy"
    assert main(["train", "--task", "crawler", "--learner", "npg-u", "--steps", "40", "--quiet", "--out", str(out),
                 "--set", "sensor_noise=0.05", "--set", "time_limit=2", "--greedy-steps", "10"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["task_options"]["sensor_noise"] == 0.05 and result["task_options"]["time_limit"] == 2.0
    quiet = npgpe.train({"task": "crawler", "learner": "npg-u", "steps": 40, "greedy_steps": 10})
    assert quiet["final_mean_params"] != result["final_mean_params"]


def test_old_module_paths_reexport_with_a_deprecation_warning():
    """The flat layout's module paths still import for one release, as the new modules, with a warning."""
    code = ("import warnings, importlib; warnings.simplefilter('error', DeprecationWarning); import npgpe\n"
            "for old, new in [('npgpe.learners', 'npgpe.algorithms'), ('npgpe.runner', 'npgpe.training'),\n"
            "                 ('npgpe.methods', 'npgpe.algorithms'), ('npgpe.envs', 'npgpe.integrations.gymnasium')]:\n"
            "    try:\n"
            "        importlib.import_module(old)\n"
            "    except DeprecationWarning as warning:\n"
            "        assert new in str(warning), warning\n"
            "    else:\n"
            "        raise SystemExit(old + ' imported without a warning')\n"
            "warnings.simplefilter('ignore', DeprecationWarning)\n"
            "from npgpe.learners import make_learner, NPGW\n"
            "from npgpe.runner import RunConfig\n"
            "import npgpe.algorithms, npgpe.training\n"
            "assert make_learner is npgpe.algorithms.make_learner and RunConfig is npgpe.training.RunConfig\n"
            "print('ok')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_layers_hold_algorithms_import_neither_tasks_nor_the_training_engine():
    """npgpe/algorithms is the innermost room: it imports nothing of tasks, training, experiments,
    integrations, recording or the CLI (per-task defaults come in as a mapping)."""
    import ast

    outer = ("tasks", "npgpe.training", "npgpe.experiments", "npgpe.integrations", "npgpe.recording", "npgpe.cli")
    root = Path(__file__).resolve().parents[2] / "npgpe" / "algorithms"
    for path in sorted(root.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            bad = [n for n in names if n.split(".")[0] == "tasks" or n.startswith(outer[1:])]
            assert not bad, f"{path.name} imports {bad}"
