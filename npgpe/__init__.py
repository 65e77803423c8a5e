"""Natural policy gradients with parameter-based exploration (Miyamae et al., NIPS 2010)."""

from npgpe import controllers
from npgpe.exploration import CholeskyGaussian, DiagonalGaussian
from npgpe.learners import LEARNERS, DivergedError, make_learner

__version__ = "0.1.0"

__all__ = ["CholeskyGaussian", "DiagonalGaussian", "DivergedError", "LEARNERS", "controllers",
           "make_learner", "__version__"]
