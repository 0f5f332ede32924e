"""Small systems defined outside sbrl whose Su constrains some coordinates only, for tests/test_own_system.py.

Each is a point mass that should move to the origin from S0 while an unsafe set lies beside its path.
"""
import math

import torch

from sbrl.envs import Ball, Box, ControlSystem, NormReward, Product, SafetySpec


def _double_integrator(state, action):
    half = state.shape[-1] // 2
    return torch.cat((state[..., half:], action), -1)


class HalfSpaceCart(ControlSystem):
    """2-D (x, v): Su is the half-space x >= 1, a Box on coordinate 0 alone."""

    def __init__(self):
        spec = SafetySpec(2, Box([-1.1, -0.05], [-0.9, 0.05]), Box([1.0], [math.inf], dims=(0,), sample_high=[3.0]),
                          Box([-3.0, -3.0], [3.0, 3.0]), NormReward((0,)))
        super().__init__(2, [-1.0], [1.0], dt=0.1, substeps=1, horizon=30, noise_std=[0.0, 0.1], noise_per_substep=False,
                         safety_spec=spec, state_names=("x", "v"))

    def dynamics(self, state, action):
        return _double_integrator(state, action)


class ProductCart(HalfSpaceCart):
    """2-D (x, v): Su is x <= -2, a Product with the velocity free (its sampling box is infinite there)."""

    def __init__(self):
        super().__init__()
        self.safety_spec = SafetySpec(2, self.safety_spec.initial_set,
                                      Product([Box([-math.inf], [-2.0], dims=(0,), sample_low=[-3.0])], state_dim=2),
                                      self.safety_spec.state_space, NormReward((0,)))


class PlanarBall(ControlSystem):
    """4-D (x, y, vx, vy): Su is a ball on the position (two of four coordinates) beside the path to the origin."""

    def __init__(self):
        spec = SafetySpec(4, Box([-1.1, -0.1, -0.05, -0.05], [-0.9, 0.1, 0.05, 0.05]), Ball([-0.5, 0.6], 0.2, dims=(0, 1)),
                          Box([-3.0, -3.0, -3.0, -3.0], [3.0, 3.0, 3.0, 3.0]), NormReward((0, 1)))
        super().__init__(4, [-1.0, -1.0], [1.0, 1.0], dt=0.1, substeps=1, horizon=30, noise_std=[0.0, 0.0, 0.1, 0.1],
                         noise_per_substep=False, safety_spec=spec, state_names=("x", "y", "vx", "vy"))

    def dynamics(self, state, action):
        return _double_integrator(state, action)
