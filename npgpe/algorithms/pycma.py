"""CMA-ES and separable CMA-ES through pycma's ask/tell, in the episodic learners' generational form
(``generational.Generational``: each candidate held H agent steps or one episode)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npgpe.algorithms import plain_state
from npgpe.algorithms.base import Hparams, number
from npgpe.algorithms.generational import Generational, horizon_field, init_mean_field
from npgpe.algorithms.registry import register_learner


@dataclass
class CMAHparams(Hparams):
    """CMA-ES through pycma: every strategy parameter is pycma's default."""

    horizon: int = horizon_field()
    population: int = number(0, 0, integer=True, doc="λ; 0: pycma's default 4 + ⌊3 ln n⌋")
    init_mean: float = init_mean_field()
    init_std: float = number(0.5, 0.0, low_open=True, doc="σ₀ of pycma")



class _TrialNormal:
    """pycma's ``randn`` option: standard normals from trial k's Generator, so pycma draws nothing
    from the global RNG. Pickled without the Generator (the caller saves it; ``load_state_dict``
    rebinds the trial's own)."""

    def __init__(self, generator: np.random.Generator):
        self.generator = generator

    def __call__(self, *shape):
        return self.generator.standard_normal(shape)

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.generator = None


_QUIET = {"verbose": -9, "verb_log": 0, "verb_disp": 0}

# What pycma's CMAEvolutionStrategy holds (pycma 4.x), every class and function its state graph refers
# to: a checkpoint may name these and nothing else (``plain_state``).
_STATE_NAMES = {
    "cma.boundary_handler": ("BoundNone", "BoundTransform"),
    # the archive is _CMASolutionDict_functional below a population of 33 and _CMASolutionDict_empty from it on
    "cma.evolution_strategy": ("CMAEvolutionStrategy", "_CMASolutionDict_functional", "_CMASolutionDict_empty",
                               "_CMAStopDict", "_StopTolXStagnation", "_cc_from_c1", "_pass"),
    "cma.optimization_tools": ("BestSolution",),
    "cma.options_parameters": ("CMAOptions", "CMAParameters", "is_feasible"),
    "cma.recombination_weights": ("RecombinationWeights",),
    "cma.sampler": ("GaussFullSampler", "GaussStandardConstant"),
    # CSA below pycma's TPA_dimension (300), TPA from it on (Ant, Humanoid); the others for any AdaptSigma
    "cma.sigma_adaptation": ("CMAAdaptSigmaCSA", "CMAAdaptSigmaTPA", "CMAAdaptSigmaNone",
                             "CMAAdaptSigmaDistanceProportional", "CMAAdaptSigmaMedianImprovement",
                             "_TPAParameters"),
    "cma.transformations": ("DiagonalDecoding", "GenoPheno", "RoundIntegerVariables"),
    "cma.utilities.utils": ("BlancClass", "MoreToWrite", "SolutionDict"),
    "numpy.linalg": ("eigh",),
}


def _admitted() -> dict:
    import importlib

    found = {}
    for module, names in _STATE_NAMES.items():
        imported = importlib.import_module(module)
        for name in names:
            if hasattr(imported, name):
                obj = getattr(imported, name)
                found[f"{getattr(obj, '__module__', module)}:{getattr(obj, '__qualname__', name)}"] = obj
    return found


def _timer_type():
    from cma.utilities.utils import ElapsedWCTime

    return ElapsedWCTime


def _solution_dicts(strategy) -> list:
    """pycma's archives of solutions in ``strategy`` (``sent_solutions``, ``archive``, ...), found in its
    attributes and theirs."""
    from cma.utilities.utils import SolutionDict

    found, seen, stack = [], set(), [strategy]
    while stack:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, SolutionDict):
            found.append(obj)
        elif hasattr(obj, "__dict__") and type(obj).__module__.startswith("cma"):
            stack.extend(vars(obj).values())
    return found


def _rekeyed(archive, key_of) -> None:
    """The archive's three dicts keyed by ``key_of[old key]`` (insertion order kept)."""
    archive._unhashed_keys = {key_of[k]: x for k, x in archive._unhashed_keys.items()}  # noqa: SLF001
    archive.data = {key_of[k]: v for k, v in archive.data.items()}
    archive.data_with_same_key = {key_of[k]: v for k, v in archive.data_with_same_key.items()}


def _dump(strategy) -> tuple[bytes, bytes]:
    """pycma's strategy as plain state; its wall-clock timer and its sampler's Generator are written as
    nothing (a fresh timer is made, the trial's Generator rebound), so the same run gives the same bytes.

    pycma keys its archives of solutions by ``hash(x.tobytes())``, which Python salts per process: they
    are written keyed by their insertion rank instead (and re-keyed by ``_load`` in the reading process),
    so that two processes write the same bytes and a resumed run finds the solutions it sent."""
    archives = _solution_dicts(strategy)
    kept = [(a._unhashed_keys, a.data, a.data_with_same_key) for a in archives]  # noqa: SLF001
    try:
        for archive in archives:
            _rekeyed(archive, {k: rank for rank, k in enumerate(archive._unhashed_keys)})  # noqa: SLF001
        return plain_state.dump(strategy, _admitted(), {_timer_type(): lambda timer: None,
                                                        _TrialNormal: lambda normal: None})
    finally:
        for archive, (unhashed, data, same) in zip(archives, kept):
            archive._unhashed_keys, archive.data, archive.data_with_same_key = unhashed, data, same  # noqa: SLF001


def _load(text: bytes, data: bytes, generator: np.random.Generator):
    import cma

    strategy = plain_state.load(text, data, _admitted(), {
        plain_state.qualified(_timer_type()): lambda value: _timer_type()(),
        plain_state.qualified(_TrialNormal): lambda value: _TrialNormal(generator)})
    if type(strategy) is not cma.CMAEvolutionStrategy or not isinstance(getattr(strategy, "opts", None), dict):
        raise ValueError("the state is not a CMAEvolutionStrategy")
    for archive in _solution_dicts(strategy):
        ranks = archive._unhashed_keys  # noqa: SLF001
        if set(archive.data) - set(ranks) or set(archive.data_with_same_key) - set(ranks):
            raise ValueError("an archive of solutions refers to solutions it does not hold")
        _rekeyed(archive, {rank: archive.key(x) for rank, x in ranks.items()})
    _check_numbers(strategy)
    strategy.opts.update(_QUIET)  # whatever the file says: pycma writes no files and prints nothing
    strategy.opts["randn"] = _TrialNormal(generator)
    strategy.logger = None
    return strategy


def _check_numbers(strategy) -> None:
    """σ > 0 and the mean, the evolution paths and C's factors finite, of the strategy's dimension
    (ValueError naming the first that is not): pycma asserts on them deep inside ``ask``."""
    n = int(strategy.N)
    sigma = float(strategy.sigma)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma is {sigma}, not a positive number")
    vectors = {"mean": strategy.mean, "pc": strategy.pc}
    if hasattr(strategy.adapt_sigma, "ps"):  # CSA's path (TPA keeps none)
        vectors["ps"] = strategy.adapt_sigma.ps
    for name, value in vectors.items():
        value = np.asarray(value)
        if value.shape != (n,) or value.dtype.kind != "f" or not np.all(np.isfinite(value)):
            raise ValueError(f"{name} is not {n} finite numbers")
    for name in ("C", "B", "D"):
        value = getattr(strategy.sm, name, None)
        if value is not None and (np.asarray(value).dtype.kind != "f" or not np.all(np.isfinite(value))):
            raise ValueError(f"the sampler's {name} is not finite")


def _rows(blobs: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Byte strings as a zero-padded uint8 matrix (K, max length) and their lengths."""
    rows = np.zeros((len(blobs), max(1, max(len(b) for b in blobs))), dtype=np.uint8)
    for k, blob in enumerate(blobs):
        rows[k, :len(blob)] = np.frombuffer(blob, dtype=np.uint8)
    return rows, np.array([len(b) for b in blobs], dtype=np.int64)


class CMAES(Generational):
    """CMA-ES (Hansen) through pycma's ask/tell, one ``cma.CMAEvolutionStrategy`` per trial.

    pycma minimises, so it is told −F_j. Its termination criteria are not consulted (the budget
    is the leaderboard's), its logger is removed (it writes files and holds the working directory)
    and it samples through the trial's Generator. ``state_dict`` writes each strategy as plain state
    (``plain_state``: JSON in the uint8 row ``strategy``, its arrays' bytes in ``strategy_arrays``,
    zero-padded, lengths beside them); their lengths change as pycma's histories grow, so the
    checkpoint check accepts any length for them (``variable_shape_state``). Loading runs no code
    from the checkpoint: only the classes and functions of ``_STATE_NAMES`` are admitted.
    """

    name = "cma-es"
    scale_powers = {"init_std": 1}
    Hparams = CMAHparams
    diagonal = False
    variable_shape_state = ("strategy", "strategy_arrays")

    def _population_size(self) -> int:
        import cma

        options = {"randn": None, **_QUIET, "seed": np.nan, "CMA_diagonal": self.diagonal, "maxiter": np.inf, "maxfevals": np.inf, "timeout": np.inf}
        if self.hparams["population"]:
            options["popsize"] = self._positive("population", self.hparams["population"], 2, "pycma's default")
        self.strategies = []
        for generator in self.rngs:
            options["randn"] = _TrialNormal(generator)
            strategy = cma.CMAEvolutionStrategy(np.full(self.n_params, self.hparams["init_mean"]),
                                                self.hparams["init_std"], dict(options))
            strategy.logger = None
            self.strategies.append(strategy)
        return self.strategies[0].popsize

    def _start(self) -> None:
        self.asked: list[list[np.ndarray] | None] = [None] * self.n_trials

    def _propose(self, k):
        self.asked[k] = self.strategies[k].ask()
        return np.array(self.asked[k])

    def _update(self, k, fitness):
        solutions = self.asked[k] if self.asked[k] is not None else list(self.candidates[k].copy())
        self.strategies[k].tell(solutions, (-fitness).tolist())
        self.asked[k] = None
        return {"mean": self.strategies[k].mean}

    def _commit(self, trials, updates):
        for k in trials:  # the strategy itself holds the new distribution
            self.theta[k] = self._theta(k)

    def _mean(self, k):
        return np.array(self.strategies[k].mean, dtype=float)

    def _scale_of(self, theta):
        return theta[..., self.n_params:].copy()

    def _theta(self, k):
        return np.concatenate([self._mean(k), np.array(self.strategies[k].stds, dtype=float)])

    def state_dict(self) -> dict[str, np.ndarray]:
        texts, data = zip(*(_dump(strategy) for strategy in self.strategies))
        (text, text_length), (arrays, arrays_length) = _rows(list(texts)), _rows(list(data))
        return {**super().state_dict(), "strategy": text, "strategy_length": text_length,
                "strategy_arrays": arrays, "strategy_arrays_length": arrays_length}

    def load_state_dict(self, state) -> None:
        if "strategy" in state and "strategy_arrays" not in state:
            raise ValueError(f"{self.name}: the checkpoint holds pycma's state as a pickle (written by an older "
                             f"npgpe); it is not loaded, since unpickling runs code: start the run again")
        rows = {}
        for key in ("strategy", "strategy_arrays"):
            for name in (key, key + "_length"):
                if name not in state:
                    raise ValueError(f"{self.name}: state_dict lacks {name}")
            data, lengths = np.asarray(state[key]), np.asarray(state[key + "_length"])
            if data.ndim != 2 or data.shape[0] != self.n_trials or lengths.shape != (self.n_trials,) \
                    or data.dtype != np.uint8 or lengths.dtype.kind not in "iu" or np.any(lengths > data.shape[1]) \
                    or np.any(lengths < 0):
                raise ValueError(f"{self.name}: state {key} must be ({self.n_trials}, L) uint8 with lengths ≤ L")
            rows[key] = [data[k, :int(lengths[k])].tobytes() for k in range(self.n_trials)]
        strategies = []
        for k in range(self.n_trials):
            try:
                strategies.append(_load(rows["strategy"][k], rows["strategy_arrays"][k], self.rngs[k]))
            except ValueError as error:
                raise ValueError(f"{self.name}: state strategy of trial {k} cannot be read: {error}") from None
        super().load_state_dict(state)
        self.strategies = strategies
        self.asked = [None] * self.n_trials
        self.theta = self._all(self._theta)


class SepCMAES(CMAES):
    """Separable CMA-ES (Ros & Hansen 2008): pycma with ``CMA_diagonal=True``, a diagonal covariance."""

    name = "sep-cma-es"
    diagonal = True


register_learner("cma-es", CMAES)
register_learner("sep-cma-es", SepCMAES)
