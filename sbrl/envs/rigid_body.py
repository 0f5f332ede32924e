"""Quaternion and rigid-body helpers shared by the 13-state systems (batched, pure torch).

Quaternions are scalar-first, Hamilton convention, rotating body vectors into the inertial frame.
The 13-state layout is ``(r[0:3], v[3:6], q[6:10], w[10:13])``.
"""

from __future__ import annotations

import torch

from sbrl.envs.system import ControlSystem


def quat_multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``p (x) q`` of ``(..., 4)`` quaternions.

    Example:
        >>> i = torch.tensor([0.0, 1.0, 0.0, 0.0]); j = torch.tensor([0.0, 0.0, 1.0, 0.0])
        >>> quat_multiply(i, j)  # i j = k
        tensor([0., 0., 0., 1.])
    """
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        dim=-1,
    )


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate body-frame vectors ``v`` (..., 3) into the inertial frame: ``R(q) v``.

    Uses ``v' = v + 2 w (u x v) + 2 u x (u x v)`` with ``q = (w, u)``, equal to the rotation matrix
    for unit quaternions.

    Example:
        >>> import math
        >>> q = torch.tensor([math.cos(0.75), 0.0, 0.0, math.sin(0.75)])
        >>> quat_rotate(q, torch.tensor([1.0, 0.0, 0.0]))  # 1.5 rad about axis 3
        tensor([0.0707, 0.9975, 0.0000])
    """
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_derivative(q: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
    """Kinematics ``q_dot = 1/2 q (x) (0, omega)`` for body angular velocity ``omega``."""
    zero = torch.zeros_like(omega[..., :1])
    return 0.5 * quat_multiply(q, torch.cat((zero, omega), dim=-1))


def rigid_body_derivative(
    state: torch.Tensor,
    thrust_body: torch.Tensor,
    moment_body: torch.Tensor,
    mass: float,
    inertia: torch.Tensor,
    gravity: torch.Tensor,
) -> torch.Tensor:
    """Time derivative of the 13-state rigid body under a body-frame force and moment.

    ``r_dot = v``, ``v_dot = R(q) F / m + gravity``, ``q_dot = 1/2 q (x) (0, w)``,
    ``w_dot = J^-1 (M - w x (J w))`` with a diagonal inertia ``J`` given as its 3 entries.
    """
    v = state[..., 3:6]
    q = state[..., 6:10]
    w = state[..., 10:13]
    v_dot = quat_rotate(q, thrust_body) / mass + gravity
    q_dot = quat_derivative(q, w)
    w_dot = (moment_body - torch.linalg.cross(w, inertia * w, dim=-1)) / inertia
    return torch.cat((v, v_dot, q_dot, w_dot), dim=-1)


def normalize_quaternion(state: torch.Tensor) -> torch.Tensor:
    """Return ``state`` with its quaternion (indices 6:10) scaled to unit norm."""
    q = state[..., 6:10]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.cat((state[..., :6], q, state[..., 10:]), dim=-1)


class RigidBodySystem(ControlSystem):
    """Base of the 13-state systems: state ``(r, v, q, w)``, noise on r and v after each step,
    the quaternion renormalised after each step, and the sets of a fly-to-the-origin task.

    S0: position in the ball of radius 0.1 around ``start_position``, zero velocities, attitude
    ``start_quaternion``. Su: the cylinder ``||r[cylinder_axes] - cylinder_center|| <= 1`` with
    ``-2 <= r[height_axis] <= 5``. S: the position box, velocities and rates in ``[-10, 10]^3``,
    the attitude uniform on the unit sphere. Reward ``-||r||_2``.
    """

    def __init__(
        self,
        *,
        action_low,
        action_high,
        dt: float,
        substeps: int,
        horizon: int,
        position_noise: float,
        velocity_noise: float,
        mass: float,
        inertia,
        gravity,
        start_position,
        start_quaternion,
        position_low,
        position_high,
        cylinder_center,
        cylinder_axes=(0, 1),
        height_axis: int = 2,
    ):
        from sbrl.envs.safety_spec import NormReward, SafetySpec
        from sbrl.envs.sets import Ball, Box, Point, Product, UnitSphere

        zeros, ten = [0.0, 0.0, 0.0], [10.0, 10.0, 10.0]
        initial = Product(
            [
                Ball(start_position, 0.1, dims=(0, 1, 2)),
                Point(zeros, dims=(3, 4, 5)),
                Point(start_quaternion, dims=(6, 7, 8, 9)),
                Point(zeros, dims=(10, 11, 12)),
            ],
            state_dim=13,
        )
        unsafe = Product(
            [Ball(cylinder_center, 1.0, dims=cylinder_axes), Box([-2.0], [5.0], dims=(height_axis,))],
            state_dim=13,
        )
        state_space = Product(
            [
                Box(position_low, position_high, dims=(0, 1, 2)),
                Box([-x for x in ten], ten, dims=(3, 4, 5)),
                UnitSphere(dims=(6, 7, 8, 9)),
                Box([-x for x in ten], ten, dims=(10, 11, 12)),
            ],
            state_dim=13,
        )
        super().__init__(
            state_dim=13,
            action_low=action_low,
            action_high=action_high,
            dt=dt,
            substeps=substeps,
            horizon=horizon,
            noise_std=[position_noise] * 3 + [velocity_noise] * 3 + [0.0] * 7,
            noise_per_substep=False,
            safety_spec=SafetySpec(13, initial, unsafe, state_space, reward=NormReward(dims=(0, 1, 2))),
            state_names=("r0", "r1", "r2", "v0", "v1", "v2", "qw", "qx", "qy", "qz", "w0", "w1", "w2"),
        )
        self.mass = float(mass)
        self.register_buffer("inertia", torch.as_tensor(inertia, dtype=torch.float32))
        self.register_buffer("gravity", torch.as_tensor(gravity, dtype=torch.float32))

    def body_wrench(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # pragma: no cover
        """Body-frame force and moment produced by ``action``."""
        raise NotImplementedError

    def dynamics(self, state, action):
        force, moment = self.body_wrench(action)
        return rigid_body_derivative(state, force, moment, self.mass, self.inertia, self.gravity)

    def project(self, state):
        return normalize_quaternion(state)

    def kinematics(self, state):
        """``(v, 0, 1/2 q (x) (0, w), 0)``: the position moves with the velocity, the attitude with the rates.

        Example:
            >>> from sbrl.envs.rocket import Rocket
            >>> s = torch.zeros(1, 13); s[0, 3:6] = torch.tensor([1.0, 2.0, 3.0]); s[0, 6] = 1.0
            >>> Rocket().kinematics(s)[0, :6].tolist()
            [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
        """
        derivative = torch.zeros_like(state)
        derivative[..., 0:3] = state[..., 3:6]
        derivative[..., 6:10] = quat_derivative(state[..., 6:10], state[..., 10:13])
        return derivative
