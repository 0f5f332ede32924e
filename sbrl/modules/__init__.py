"""Networks and the neural SDE world model."""

from sbrl.modules.barrier import BarrierNetwork, SoftBarrier
from sbrl.modules.brownian import GridBrownian
from sbrl.modules.expectation import GaussianExpectation, gauss_hermite, sigma_points
from sbrl.modules.neural_sde import SOLVERS, NeuralSDE, check_sde_interface, euler_maruyama, sdeint_step
from sbrl.modules.normalizer import Normalizer
from sbrl.modules.policy import BoundedMLP, DeterministicPolicy

__all__ = [
    "BarrierNetwork", "BoundedMLP", "DeterministicPolicy", "GaussianExpectation", "GridBrownian", "NeuralSDE",
    "Normalizer", "SOLVERS", "SoftBarrier", "check_sde_interface", "euler_maruyama", "gauss_hermite", "sdeint_step",
    "sigma_points",
]
