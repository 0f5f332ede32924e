"""Quadrotor (UAV) maneuvering around an obstacle, 13 states and 4 rotor thrusts (``quadrotor``)."""

from __future__ import annotations

import torch

from sbrl.envs.rigid_body import RigidBodySystem


class Quadrotor(RigidBodySystem):
    """A quadrotor ``(r, v, q, w)`` driven by four rotor thrusts ``f1..f4`` in ``[0, 12]`` (hover 2.5).

    Index 2 of r is altitude; gravity ``(0, 0, -g)``; m = 1, J = I, rotor arm l/2 = 0.5, yaw drag
    c = 0.01. Body thrust ``(0, 0, sum f)``; moments ``Mx = l/2 (f4 - f2)``, ``My = l/2 (f3 - f1)``,
    ``Mz = c (f1 - f2 + f3 - f4)``. dt = 0.02 s, one Euler step, horizon 80, quaternion renormalised;
    noise ``0.1 sqrt(dt)`` on r and ``0.05 sqrt(dt)`` on v after each step.

    * S0: r in the ball of radius 0.1 around (-8, -6, 9), v = w = 0, q = (1, 0, 0, 0).
    * Su: ``(x + 4.5)^2 + (y + 4)^2 <= 1`` and ``-2 <= z <= 5`` (on the straight path to the origin).
    * S: r in ``[-12, 4] x [-10, 4] x [-3, 12]``, v, w in ``[-10, 10]^3``, q uniform.
    * Reward ``r = -||r||_2``.

    Example:
        >>> hover = torch.zeros(1, 13); hover[0, 6] = 1.0
        >>> Quadrotor().dynamics(hover, torch.full((1, 4), 2.5)).abs().max().item()
        0.0
    """

    name = "quadrotor"

    def __init__(
        self,
        position_noise: float = 0.1,
        velocity_noise: float = 0.05,
        dt: float = 0.02,
        substeps: int = 1,
        horizon: int = 80,
        mass: float = 1.0,
        inertia=(1.0, 1.0, 1.0),
        length: float = 1.0,
        yaw_drag: float = 0.01,
        gravity: float = 10.0,
    ):
        super().__init__(
            action_low=[0.0] * 4,
            action_high=[12.0] * 4,
            dt=dt,
            substeps=substeps,
            horizon=horizon,
            position_noise=position_noise,
            velocity_noise=velocity_noise,
            mass=mass,
            inertia=inertia,
            gravity=[0.0, 0.0, -float(gravity)],
            start_position=[-8.0, -6.0, 9.0],
            start_quaternion=[1.0, 0.0, 0.0, 0.0],
            position_low=[-12.0, -10.0, -3.0],
            position_high=[4.0, 4.0, 12.0],
            cylinder_center=[-4.5, -4.0],
        )
        self.arm = float(length) / 2
        self.yaw_drag = float(yaw_drag)

    def body_wrench(self, action):
        f1, f2, f3, f4 = action.unbind(-1)
        zero = torch.zeros_like(f1)
        force = torch.stack((zero, zero, f1 + f2 + f3 + f4), dim=-1)
        moment = torch.stack(
            (self.arm * (f4 - f2), self.arm * (f3 - f1), self.yaw_drag * (f1 - f2 + f3 - f4)), dim=-1
        )
        return force, moment
