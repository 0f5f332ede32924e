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


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """The inverse rotation of unit quaternions ``(..., 4)``: ``R(q*) = R(q)^T``."""
    return torch.cat((q[..., :1], -q[..., 1:]), -1)


class RigidBodyFrame:
    """The body frame of the 13-state layout ``(r, v, q, w)`` for a learned model's drift.

    A rigid body's own forces (thrust, rotor forces) act in its body frame, so the inertial
    acceleration is ``R(q)`` times a function that does not turn with the body: for the rocket
    ``v_dot = R(q) F(a) / m + g``. A network of the raw state has to learn that product of the
    quaternion and the action, and at an attitude it has not seen it is wrong. In this frame the
    network outputs the velocity block of the drift in body coordinates (:meth:`to_world` turns it
    by ``R(q)``; the body rates ``w`` are body coordinates already) and reads, beside the state,
    the velocity and gravity's direction in body coordinates (:meth:`features`): what the rocket
    needs is then constant in the attitude. Only the layout and the direction of gravity are used,
    as in :class:`~sbrl.control.BodyFrameFeatures`; no mass, inertia or force law.

    With ``invariant=True`` the networks read only what does not change when the body is moved or
    turned about gravity's axis, which leaves a rigid body's dynamics in a uniform field as they
    are: the body rates ``w`` (:attr:`kept_coordinates`) and the two body-frame features, not the
    position or the attitude itself. The drift's position block is then also written in body
    coordinates, and its quaternion block as a body rate ``q^-1 (x) x_q`` (:meth:`to_world` turns
    them back by ``R(q)`` and ``q (x)``): ``r_dot = v`` is ``R(q)`` times the velocity feature, and the
    kinematics ``1/2 q (x) (0, w)`` and the renormalisation after an Euler step are ``q (x)`` a
    function of ``w`` alone, so the drift is equivariant under those moves. So that the transition
    density is too, the diagonal diffusion is one value per turning block (:attr:`isotropic_blocks`:
    position, velocity, quaternion), as the rocket's and the quadrotor's noise is (a body with
    noise of another shape per axis would need ``invariant=False``). What the model learns at one
    place and heading then holds at every other, where a moving policy arrives.

    With ``body_fixed_actuators=True`` as well, the frame states how a body whose actuators are
    fixed to it moves in a uniform field without drag: the body-frame force and torque are affine
    functions of the action. Then every part of the drift is linear in known inputs, with unknown
    coefficients (mass, inertia, the actuators' force and torque maps, gravity):

    * the velocity's, in body coordinates: ``R(q)^T v_dot = F(a) / m + R(q)^T g``, affine in the
      action and the gravity feature; the position's, ``r_dot = v``, is the kinematics prior's;
    * the rates': Euler's equations ``w_dot = J^-1 (M(a) - w x J w)``, affine in the action and the
      products ``w_i w_j`` (:meth:`linear_features`);
    * the attitude's: the kinematics prior's alone (:attr:`fixed_coordinates`), which is exact
      once the step is projected onto the unit sphere as the system's own step is.

    So the model needs no drift network (``drift_network = False``): its drift is the linear path,
    each block reading only its own inputs (:attr:`linear_reads`), which least squares solves
    exactly (:meth:`~sbrl.modules.NeuralSDE.fit_linear_path`). The noise is taken to be the same
    everywhere (``constant_diffusion``), as the rocket's and the quadrotor's is. Nothing of this
    bends where the data ends: what the model has learned holds at any rate, tilt or speed the
    policy reaches. A body with drag, or with forces that depend on the state, would need it ``False``.

    Args:
        down: gravity's direction in the inertial frame, 3 entries (normalised here).
        velocity_scale (float): the velocity feature is ``R(q)^T v / velocity_scale`` (S's half-width of v).
        invariant (bool): the networks read only ``w`` and the features (see above). Default ``False``:
            they read the whole state beside the features, and the quaternion block is not turned.
        body_fixed_actuators (bool): with ``invariant``, the drift is linear in known inputs and the
            noise the same everywhere (see above). Default ``False``.

    Example:
        >>> frame = RigidBodyFrame(down=[0.0, 0.0, -1.0], velocity_scale=10.0)
        >>> s = torch.zeros(2, 13); s[:, 6] = 1.0; s[1, 6:10] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # upside down
        >>> frame.features(s)[:, 3:].tolist()  # gravity in body coordinates
        [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]
        >>> x = torch.randn(2, 13)
        >>> torch.allclose(frame.to_world(s, frame.to_body(s, x)), x)
        True
        >>> invariant = RigidBodyFrame(down=[0.0, 0.0, -1.0], velocity_scale=10.0, invariant=True)
        >>> invariant.kept_coordinates, torch.allclose(invariant.to_world(s, invariant.to_body(s, x)), x)
        ((10, 11, 12), True)
        >>> actuated = RigidBodyFrame(down=[0.0, 0.0, -1.0], velocity_scale=10.0, invariant=True, body_fixed_actuators=True)
        >>> actuated.drift_network, actuated.fixed_coordinates, actuated.linear_features(s).shape
        (False, (6, 7, 8, 9), torch.Size([2, 6]))
    """

    out_features = 6

    def __init__(self, down, velocity_scale: float, invariant: bool = False, body_fixed_actuators: bool = False):
        down = torch.as_tensor(down, dtype=torch.float32).reshape(-1)
        if down.shape != (3,) or not bool(torch.isfinite(down).all()) or float(down.norm()) == 0.0:
            raise ValueError(f"down={down.tolist()!r} must be a finite, nonzero 3-vector (gravity's direction).")
        if not velocity_scale > 0:
            raise ValueError(f"velocity_scale={velocity_scale!r} must be > 0 (S's half-width of the velocity).")
        if not isinstance(invariant, bool):
            raise TypeError(f"invariant={invariant!r} must be a bool.")
        if not isinstance(body_fixed_actuators, bool):
            raise TypeError(f"body_fixed_actuators={body_fixed_actuators!r} must be a bool.")
        if body_fixed_actuators and not invariant:
            raise ValueError(
                "body_fixed_actuators=True needs invariant=True (the drift's inputs are then the body rates and the body-frame "
                "features, which only the invariant frame keeps apart); set both, or neither."
            )
        self.down = down / down.norm()
        self.velocity_scale = float(velocity_scale)
        self.invariant = invariant
        # the state coordinates the networks read beside the features (None: all of them)
        self.kept_coordinates = (10, 11, 12) if invariant else None
        # the blocks that turn with the body, whose diffusion must then be the same in each direction
        self.isotropic_blocks = ((0, 1, 2), (3, 4, 5), (6, 7, 8, 9)) if invariant else None
        self.body_fixed_actuators = body_fixed_actuators
        # the drift's structure (see above); the defaults are a plain model's
        self.drift_network = not body_fixed_actuators
        self.constant_diffusion = body_fixed_actuators
        self.fixed_coordinates = (6, 7, 8, 9) if body_fixed_actuators else ()
        self.linear_out_features = 6 if body_fixed_actuators else 0          # linear_features' size
        # what each block's linear path reads besides the action: the position and velocity the body-frame features, the rates w and their products
        self.linear_reads = (((0, 1, 2, 3, 4, 5), ("features",)), ((10, 11, 12), ("kept", "linear"))) if body_fixed_actuators else None

    def linear_features(self, state: torch.Tensor) -> torch.Tensor:
        """The products ``w_i w_j / 100`` (``i <= j``) of the body rates, ``(*batch, 6)``: Euler's gyroscopic term ``w x J w`` is linear in them."""
        w = state[..., 10:13] / 10.0
        i, j = torch.triu_indices(3, 3)
        return w[..., i] * w[..., j]

    def _rotated(self, q: torch.Tensor, x: torch.Tensor, inverse: bool) -> torch.Tensor:
        q = q.expand(*x.shape[:-1], 4)
        turn = quat_conjugate(q) if inverse else q
        v = quat_rotate(turn, x[..., 3:6])
        if not self.invariant:
            return torch.cat((x[..., :3], v, x[..., 6:]), -1)
        return torch.cat((quat_rotate(turn, x[..., :3]), v, quat_multiply(turn, x[..., 6:10]), x[..., 10:]), -1)

    def features(self, state: torch.Tensor) -> torch.Tensor:
        """``(R(q)^T v / velocity_scale, R(q)^T down)``, ``(*batch, 6)``."""
        inverse = quat_conjugate(state[..., 6:10])
        velocity = quat_rotate(inverse, state[..., 3:6]) / self.velocity_scale
        return torch.cat((velocity, quat_rotate(inverse, self.down.to(state).expand_as(velocity))), -1)

    def to_body(self, state: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``x`` with its velocity block ``x[..., 3:6]`` in body coordinates (``R(q)^T``), and with ``invariant`` its position block too and its quaternion block as ``q^-1 (x) x[..., 6:10]``; ``x`` may carry leading dimensions before the state's."""
        return self._rotated(state[..., 6:10], x, inverse=True)

    def to_world(self, state: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`to_body` (for unit ``q``): the velocity block turned by ``R(q)``, with ``invariant`` the position block too and the quaternion block by ``q (x)``."""
        return self._rotated(state[..., 6:10], x, inverse=False)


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

    def model_frame(self, invariant: bool = False, body_fixed_actuators: bool = False) -> RigidBodyFrame:
        """The body frame (:class:`RigidBodyFrame`, ``invariant`` and ``body_fixed_actuators`` passed on), the velocity feature scaled by S's half-width of v (10)."""
        return RigidBodyFrame(self.gravity, velocity_scale=10.0, invariant=invariant, body_fixed_actuators=body_fixed_actuators)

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
