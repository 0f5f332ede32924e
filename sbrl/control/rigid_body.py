"""Hand-written controllers of the 13-state systems: a position PD for the rocket, a cascaded PD for the quadrotor."""

from __future__ import annotations

import torch
from torch import nn

from sbrl._validation import check_last_dim, check_positive_float
from sbrl.envs.rigid_body import quat_conjugate, quat_rotate


class RocketPD(nn.Module):
    """``T_B = R(q)^T m (-kp r - kd v - g)``: the thrust that makes the inertial acceleration a PD on position.

    The attitude is not controlled; the body-frame thrust is recomputed from the current attitude
    every step, clipped to the action bounds.

    Args:
        system: a :class:`~sbrl.envs.Rocket` (its mass, gravity and action bounds are used).
        kp, kd (float > 0): the position and velocity gains.
    """

    def __init__(self, system, kp: float = 8.0, kd: float = 6.0):
        super().__init__()
        self.kp, self.kd = check_positive_float("kp", kp), check_positive_float("kd", kd)
        self.mass = float(system.mass)
        self.register_buffer("gravity", system.gravity.detach().clone())
        self.register_buffer("low", system.action_low.detach().clone())
        self.register_buffer("high", system.action_high.detach().clone())

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        check_last_dim("state", state, 13)
        r, v, q = state[..., 0:3], state[..., 3:6], state[..., 6:10]
        force = self.mass * (-self.kp * r - self.kd * v - self.gravity)
        return quat_rotate(quat_conjugate(q), force).clamp(self.low, self.high)


class QuadrotorCascadedPD(nn.Module):
    """A cascaded PD: position to a desired force, the force's direction to an attitude moment, both to rotor thrusts.

    The outer loop asks for the inertial force ``m (-kp (r - r*) - kd v - g)`` towards the target
    ``r* = (0, 0, altitude)``: it flies over obstacles no higher than ``altitude``. The thrust is
    that force along the current body z axis; the inner loop turns the body z axis towards the
    force with the moment ``k_att e - k_rate w`` (``e`` the rotation vector between the two axes,
    in the body frame; no yaw control: its authority is 100 times smaller). The mixer inverts the
    rotors' map to (thrust, moments); rotor thrusts are clipped to their bounds.

    Args:
        system: a :class:`~sbrl.envs.Quadrotor`.
        kp, kd (float > 0): outer-loop gains.
        k_att, k_rate (float > 0): inner-loop gains.
        altitude (float): the target's altitude.
    """

    def __init__(self, system, kp: float = 8.0, kd: float = 3.0, k_att: float = 80.0, k_rate: float = 12.0, altitude: float = 5.5):
        super().__init__()
        self.kp, self.kd = check_positive_float("kp", kp), check_positive_float("kd", kd)
        self.k_att, self.k_rate = check_positive_float("k_att", k_att), check_positive_float("k_rate", k_rate)
        self.mass = float(system.mass)
        arm, drag = system.arm, system.yaw_drag
        mixer = torch.tensor([[1.0, 1.0, 1.0, 1.0], [0.0, -arm, 0.0, arm], [-arm, 0.0, arm, 0.0], [drag, -drag, drag, -drag]])
        self.register_buffer("unmix", torch.linalg.inv(mixer))
        self.register_buffer("target", torch.tensor([0.0, 0.0, float(altitude)]))
        self.register_buffer("gravity", system.gravity.detach().clone())
        self.register_buffer("low", system.action_low.detach().clone())
        self.register_buffer("high", system.action_high.detach().clone())

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        check_last_dim("state", state, 13)
        r, v, q, w = state[..., 0:3], state[..., 3:6], state[..., 6:10], state[..., 10:13]
        force = self.mass * (-self.kp * (r - self.target) - self.kd * v - self.gravity)
        body_z = quat_rotate(q, torch.zeros_like(r) + torch.tensor([0.0, 0.0, 1.0], device=r.device))
        thrust = (force * body_z).sum(-1, keepdim=True).clamp(0.0, float(self.high.sum()))
        wanted = force / force.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        error = quat_rotate(quat_conjugate(q), torch.linalg.cross(body_z, wanted, dim=-1))
        moment = self.k_att * error[..., :2] - self.k_rate * w[..., :2]
        wrench = torch.cat((thrust, moment, torch.zeros_like(thrust)), -1)
        return (wrench @ self.unmix.T).clamp(self.low, self.high)
