"""Natural policy gradients with parameter-based exploration (Miyamae et al., NIPS 2010).

The public API::

    npgpe.train(config, out=None) -> dict        what `npgpe train` does (a run directory when out is given)
    npgpe.evaluate(task, params, steps, seed)    greedy mean reward per step of controller parameters
    npgpe.load_run(path)                         a finished run: config, result, curves, policy
    npgpe.register_learner(name, cls, defaults)  add a learner (see npgpe.algorithms.Learner)
    npgpe.experiments.sweep.run_sweep(cells, out)  many runs as Ray tasks, here or on a cluster (`npgpe sweep`)
    tasks.register(name, spec)                   add a task (see tasks.TaskSpec)

The rooms: algorithms/ (learners), controllers (ψ), training/ (the loop, its callbacks, run
directories), experiments/ (sweeps, the leaderboard), integrations/ (gymnasium, Stable-Baselines3),
recording/ (rerun), cli/. docs/DESIGN.md walks through them.

Importing it registers a gymnasium environment per task (``npgpe/Crawler-v0``, ...).
"""

from npgpe import _kernels

_kernels.pin()  # before anything loads NumPy: the same SIMD kernels on every x86-64 CPU (npgpe/_kernels.py)

from npgpe import _moved, algorithms, controllers  # noqa: E402
from npgpe.algorithms import (CholeskyGaussian, DiagonalGaussian, DivergedError, Hparams, Learner, learner_names,
                              make_learner, register_learner)
from npgpe.integrations import gymnasium as _gymnasium
from npgpe.training import (Callback, Run, RunConfig, default_hparams, evaluate, load_run, train)

_gymnasium.register_envs()
_moved.install()

__version__ = "0.1.0"

__all__ = ["Callback", "CholeskyGaussian", "DiagonalGaussian", "DivergedError", "Hparams", "Learner", "Run",
           "RunConfig", "algorithms", "controllers", "default_hparams", "evaluate", "learner_names", "load_run",
           "make_learner", "register_learner", "train", "__version__"]
