"""Rocket powered landing, 13 states and 3 thrust actions (the ``rocket`` system)."""

from __future__ import annotations

import math

import torch

from sbrl.envs.rigid_body import RigidBodySystem


class Rocket(RigidBodySystem):
    """A rigid rocket ``(r, v, q, w)`` driven by a body-frame thrust vector ``T_B`` in ``[-20, 20]^3``.

    Index 0 of r is altitude; gravity ``(-g, 0, 0)``; m = 1, J = diag(0.5, 1, 1), the thrust acts at
    ``r_T = (-l/2, 0, 0)`` (l = 1). ``v_dot = R(q) T_B / m + gravity``,
    ``w_dot = J^-1 (r_T x T_B - w x J w)``, no drag, constant mass. dt = 0.1 s, one Euler step,
    horizon 40, quaternion renormalised after each step. Noise after each step: ``0.1 sqrt(dt)`` on
    r and ``0.05 sqrt(dt)`` on v, none on q and w.

    * S0: r in the ball of radius 0.1 around (10, -8, 5), v = w = 0, q = (cos 0.75, 0, 0, sin 0.75).
    * Su: ``(r0 - 5)^2 + r1^2 <= 1`` and ``-2 <= r2 <= 5``.
    * S: r in ``[-5, 15] x [-15, 5] x [-5, 10]``, v, w in ``[-10, 10]^3``, q uniform.
    * Reward ``r = -||r||_2``.

    Example:
        >>> upright = torch.zeros(1, 13); upright[0, 6] = 1.0
        >>> Rocket().dynamics(upright, torch.tensor([[10.0, 0.0, 0.0]])).abs().max().item()
        0.0
    """

    name = "rocket"

    def __init__(
        self,
        position_noise: float = 0.1,
        velocity_noise: float = 0.05,
        dt: float = 0.1,
        substeps: int = 1,
        horizon: int = 40,
        mass: float = 1.0,
        inertia=(0.5, 1.0, 1.0),
        length: float = 1.0,
        gravity: float = 10.0,
    ):
        super().__init__(
            action_low=[-20.0] * 3,
            action_high=[20.0] * 3,
            dt=dt,
            substeps=substeps,
            horizon=horizon,
            position_noise=position_noise,
            velocity_noise=velocity_noise,
            mass=mass,
            inertia=inertia,
            gravity=[-float(gravity), 0.0, 0.0],
            start_position=[10.0, -8.0, 5.0],
            start_quaternion=[math.cos(0.75), 0.0, 0.0, math.sin(0.75)],
            position_low=[-5.0, -15.0, -5.0],
            position_high=[15.0, 5.0, 10.0],
            cylinder_center=[5.0, 0.0],
        )
        self.register_buffer("thrust_point", torch.tensor([-float(length) / 2, 0.0, 0.0]))

    def body_wrench(self, action):
        return action, torch.linalg.cross(self.thrust_point.expand_as(action), action, dim=-1)
