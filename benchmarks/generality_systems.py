"""Small systems outside the paper's four, each with a hand-written controller: the generality suite of benchmarks/generality.py.

They check that the defaults, chosen on the four systems, hold on systems the method has never
seen. They are not for tuning. Each class is a ``ControlSystem`` as a user would write one, and
:data:`REFERENCES` maps its name to the controller an engineer would try first.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule

from sbrl.envs import Ball, Box, ControlSystem, NormReward, SafetySpec


class Navigation(ControlSystem):
    """A point mass (x, y, vx, vy) driven by bounded accelerations to the origin; a disc of radius 0.4 at
    (-1, 0) lies on the straight path from S0 (around (-2, 0)), so the task needs a detour."""

    name = "navigation"

    def __init__(self, noise: float = 0.05):
        spec = SafetySpec(
            4, Box([-2.05, -0.05, -0.01, -0.01], [-1.95, 0.05, 0.01, 0.01]), Ball([-1.0, 0.0], 0.4, dims=(0, 1)),
            Box([-3.0, -3.0, -2.0, -2.0], [3.0, 3.0, 2.0, 2.0]), NormReward((0, 1)),
        )
        super().__init__(4, [-1.0, -1.0], [1.0, 1.0], dt=0.1, substeps=2, horizon=60, noise_std=[0.0, 0.0, noise, noise],
                         noise_per_substep=False, safety_spec=spec, state_names=("x", "y", "vx", "vy"))

    def dynamics(self, state, action):
        return torch.cat((state[..., 2:], action), -1)

    def kinematics(self, state):
        return torch.cat((state[..., 2:], torch.zeros_like(state[..., 2:])), -1)


class TorquePendulum(ControlSystem):
    """An inverted pendulum (theta from upright, omega) whose torque cannot hold it beyond about 0.85 rad; a
    wall at theta >= 0.6 on one side is the unsafe set (a half-space on one coordinate)."""

    name = "torque_pendulum"

    def __init__(self, noise: float = 0.05):
        spec = SafetySpec(
            2, Box([-0.3, -0.1], [0.3, 0.1]), Box([0.6], [math.inf], dims=(0,), sample_high=[math.pi]),
            Box([-math.pi, -6.0], [math.pi, 6.0]), lambda s, a: -(s[..., 0] ** 2 + 0.1 * s[..., 1] ** 2),
        )
        super().__init__(2, [-7.5], [7.5], dt=0.05, substeps=5, horizon=80, noise_std=[0.0, noise], noise_per_substep=True,
                         safety_spec=spec, state_names=("theta", "omega"))

    def dynamics(self, state, action):
        theta, omega = state[..., 0], state[..., 1]
        return torch.stack((omega, 9.81 * torch.sin(theta) - 0.1 * omega + action[..., 0]), -1)

    def kinematics(self, state):
        return torch.stack((state[..., 1], torch.zeros_like(state[..., 1])), -1)


class WallCart(ControlSystem):
    """A cart (x, v) that must come to rest at x = 0.8 from x = -1 without touching the wall at x >= 1 (a
    half-space on the position alone; the velocity is free)."""

    name = "wall_cart"

    def __init__(self, noise: float = 0.1):
        spec = SafetySpec(
            2, Box([-1.1, -0.05], [-0.9, 0.05]), Box([1.0], [math.inf], dims=(0,), sample_high=[3.0]),
            Box([-3.0, -3.0], [3.0, 3.0]), lambda s, a: -(s[..., 0] - 0.8).abs(),
        )
        super().__init__(2, [-1.0], [1.0], dt=0.1, substeps=1, horizon=40, noise_std=[0.0, noise], noise_per_substep=False,
                         safety_spec=spec, state_names=("x", "v"))

    def dynamics(self, state, action):
        return torch.stack((state[..., 1], action[..., 0]), -1)

    def kinematics(self, state):
        return torch.stack((state[..., 1], torch.zeros_like(state[..., 1])), -1)


def _module(act, system: ControlSystem) -> TensorDictModule:
    low, high = system.action_low, system.action_high
    return TensorDictModule(lambda obs: torch.maximum(torch.minimum(act(obs), high.to(obs)), low.to(obs)),
                            in_keys=["observation"], out_keys=["action"])


def navigation_detour(system: Navigation) -> TensorDictModule:
    """PD to a waypoint above the disc, (-1, 0.8), until the mass passes x = -1.2, then PD to the origin."""
    def act(obs):
        p, v = obs[..., :2], obs[..., 2:]
        target = torch.where((p[..., :1] < -1.2), torch.tensor([-1.0, 0.8]).to(obs), torch.zeros(2).to(obs))
        return 2.0 * (target - p) - 2.0 * v
    return _module(act, system)


def pendulum_lqr(system: TorquePendulum) -> TensorDictModule:
    """The LQR gain of the linearisation at the upright, Q = diag(1, 0.1), R = 0.01, clipped to the torque limit."""
    from sbrl.control import discrete_lqr

    a, b = torch.tensor([[0.0, 1.0], [9.81, -0.1]]), torch.tensor([[0.0], [1.0]])
    gain = discrete_lqr(a, b, torch.diag(torch.tensor([1.0, 0.1])), torch.tensor([[0.01]]), dt=system.dt).float()
    return _module(lambda obs: -(obs @ gain.T.to(obs)), system)


def wall_cart_pd(system: WallCart) -> TensorDictModule:
    """PD to x = 0.8, critically damped: a = -3 (x - 0.8) - 3 v (with less damping the noise carries it into the wall)."""
    return _module(lambda obs: (-3.0 * (obs[..., :1] - 0.8) - 3.0 * obs[..., 1:]), system)


REFERENCES = {"navigation": (Navigation, navigation_detour), "torque_pendulum": (TorquePendulum, pendulum_lqr),
              "wall_cart": (WallCart, wall_cart_pd)}
