"""A cart that must stop before the wall at x = 1: a system defined outside sbrl, for tests/test_own_system.py."""
import math

import torch

from sbrl.envs import Box, ControlSystem, Product, SafetySpec


class Wall(ControlSystem):
    def __init__(self, noise: float = 0.1):
        spec = SafetySpec(
            2, initial_set=Box([-1.1, -0.05], [-0.9, 0.05]),
            unsafe_set=Product([Box([1.0], [math.inf], dims=(0,), sample_high=[3.0])], state_dim=2),
            state_space=Box([-3.0, -3.0], [3.0, 3.0]), reward=lambda s, a: -(s[..., 0] - 0.8).abs(),
        )
        super().__init__(2, [-1.0], [1.0], dt=0.1, substeps=1, horizon=40, noise_std=[0.0, noise],
                         noise_per_substep=False, safety_spec=spec, state_names=("x", "v"))

    def dynamics(self, state, action):
        return torch.stack((state[..., 1], action[..., 0]), -1)
