"""Networks and the neural SDE world model."""

from sbrl.modules.brownian import GridBrownian
from sbrl.modules.neural_sde import SOLVERS, NeuralSDE
from sbrl.modules.normalizer import Normalizer

__all__ = ["GridBrownian", "NeuralSDE", "Normalizer", "SOLVERS"]
