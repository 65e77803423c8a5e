"""The learners, registered by name: one module per family, the registry, distributions and baselines.

    base               Hparams, the Learner protocol, the K-trial base class
    registry           register_learner, make_learner, default_hparams (no task knowledge)
    distributions      μ(w̃|θ): Cholesky and diagonal Gaussians; eq. (5), once
    lowrank            μ(w̃|θ) = N(w, D² + UUᵀ) and its natural gradient by conjugate gradients (npg-w-lowrank)
    reward_baselines   b of θ ← θ + α (r − b) z̃: average, optimal, optimal-per-parameter
    gpomdp             the trace and update shared by the online learners (section 2.3)
    npgpe              NPG(w) = NPGPE (Algorithm 1) and its variants: npg-w-diag, npg-w-bounded, npg-w-episodic,
                       npg-w-lowrank, vpg-w
    control_based      NPG(u) (eq. (3)) and VPG(u)
    nac                NAC(u)
    episodic           ARS, PGPE, SNES, xNES, FD: generations of candidates held H steps each
    pycma              CMA-ES and sep-CMA-ES through pycma

Importing this package registers all of them.
"""

from npgpe.algorithms.base import (DivergedError, Hparams, Learner, LearnerBase, choice, is_parameter_based,
                                   number)
from npgpe.algorithms.distributions import CholeskyGaussian, DiagonalGaussian, natural_cholesky_gradient
from npgpe.algorithms.registry import (canonical_name, default_hparams, learner_class, learner_names, make_learner,
                                       register_learner, resolve_hparams)
from npgpe.algorithms.npgpe import NPGW, VPGW, NPGWBounded, NPGWDiagonal, NPGWEpisodic
from npgpe.algorithms.control_based import NPGU, VPGU
from npgpe.algorithms.nac import NACU
from npgpe.algorithms.episodic import ARS, PGPE, SNES, XNES, FiniteDifference, nes_utilities
from npgpe.algorithms.pycma import CMAES, SepCMAES

#: The leaderboard's episodic direct-policy-search learners (generations of candidates held H steps).
EPISODIC_LEARNERS = ("ars", "pgpe", "cma-es", "sep-cma-es", "snes", "xnes", "fd")

__all__ = ["ARS", "CMAES", "CholeskyGaussian", "DiagonalGaussian", "DivergedError", "EPISODIC_LEARNERS",
           "FiniteDifference", "Hparams", "Learner", "LearnerBase", "NACU", "NPGU", "NPGW", "NPGWBounded",
           "NPGWDiagonal", "NPGWEpisodic", "PGPE", "SNES", "SepCMAES", "VPGU", "VPGW", "XNES", "canonical_name", "choice",
           "default_hparams", "is_parameter_based", "learner_class", "learner_names", "make_learner",
           "natural_cholesky_gradient", "nes_utilities", "number", "register_learner", "resolve_hparams"]
