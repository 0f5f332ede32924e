"""Networks and the neural SDE world model."""

from sbrl.modules.barrier import BarrierNetwork, SoftBarrier
from sbrl.modules.brownian import GridBrownian
from sbrl.modules.ensemble import EnsembleLinear, NeuralSDEEnsemble
from sbrl.modules.expectation import GaussianExpectation, gauss_hermite, sigma_points
from sbrl.modules.known_sde import BrownianMotionWithDrift
from sbrl.modules.grid_barrier import GridBarrier
from sbrl.modules.gaussian_policy import BoxNormalizedMLP, make_gaussian_actor, make_value_network
from sbrl.modules.lagrange import LagrangeMultiplier
from sbrl.modules.neural_sde import SOLVERS, NeuralSDE, check_sde_interface, euler_maruyama, sdeint_step
from sbrl.modules.normalizer import Normalizer
from sbrl.modules.policy import BoundedMLP, DeterministicPolicy

__all__ = [
    "BarrierNetwork", "BoundedMLP", "BrownianMotionWithDrift", "EnsembleLinear", "NeuralSDEEnsemble", "BoxNormalizedMLP", "DeterministicPolicy", "GaussianExpectation", "GridBarrier", "GridBrownian",
    "LagrangeMultiplier", "NeuralSDE", "Normalizer", "SOLVERS", "SoftBarrier", "check_sde_interface", "euler_maruyama",
    "gauss_hermite", "make_gaussian_actor", "make_value_network", "sdeint_step", "sigma_points",
]
