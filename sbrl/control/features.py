"""Policy input features that carry a rigid body's known frame structure."""

from __future__ import annotations

import torch
from torch import nn

from sbrl._validation import check_last_dim
from sbrl.envs.rigid_body import RigidBodySystem, quat_conjugate, quat_rotate


class BodyFrameFeatures(nn.Module):
    """``s -> (s, R(q)^T r, R(q)^T v, R(q)^T g_hat)``: the state with position, velocity and gravity's direction in the body frame.

    A rigid body's thrust acts in the body frame, so the hand-written controllers rotate an
    inertial-frame PD force by ``R(q)^T`` (:class:`~sbrl.control.RocketPD`): a product of the
    quaternion and the position that a small MLP of the raw state approximates poorly. With these
    features that controller is linear in the input. Nothing about the dynamics is used, only the
    state's layout (``r, v, q, w``: :class:`~sbrl.envs.rigid_body.RigidBodySystem`) and the direction
    of gravity.

    Args:
        system (RigidBodySystem): the rocket or quadrotor (its gravity vector).

    Example:
        >>> from sbrl.envs import make
        >>> features = BodyFrameFeatures(make("rocket").system)
        >>> state = make("rocket").safety_spec.sample_initial(4)
        >>> features(state).shape, features.out_features
        (torch.Size([4, 22]), 22)
    """

    def __init__(self, system: RigidBodySystem):
        super().__init__()
        if not isinstance(system, RigidBodySystem):
            raise TypeError(f"BodyFrameFeatures needs a rigid body (rocket, quadrotor), got {type(system).__name__}; use the raw state instead.")
        gravity = system.gravity.detach().clone().reshape(3)
        self.register_buffer("down", gravity / gravity.norm())
        self.out_features = 13 + 9

    def box(self, low, high) -> tuple[torch.Tensor, torch.Tensor]:
        """The box the features stay in while the state stays in ``[low, high]`` (13 bounds each).

        The state's own bounds, then for each rotated vector (position, velocity) the ball that
        holds its box, and ``[-1, 1]`` for gravity's direction: a rotation keeps a vector's norm.

        Example:
            >>> from sbrl.envs import make
            >>> low, high = BodyFrameFeatures(make("rocket").system).box(*make("rocket").safety_spec.state_box())
            >>> low.shape, round(float(high[13]), 2), float(high[19])
            (torch.Size([22]), 23.45, 1.0)
        """
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        check_last_dim("low", low, 13), check_last_dim("high", high, 13)
        radius = [torch.maximum(low[k : k + 3].abs(), high[k : k + 3].abs()).norm().expand(3) for k in (0, 3)]
        extra = torch.cat([*radius, torch.ones(3)])
        return torch.cat([low, -extra]), torch.cat([high, extra])

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        check_last_dim("state", state, 13)
        inverse = quat_conjugate(state[..., 6:10])
        body = [quat_rotate(inverse, state[..., k : k + 3]) for k in (0, 3)]
        body.append(quat_rotate(inverse, self.down.expand_as(state[..., :3])))
        return torch.cat([state, *body], -1)


__all__ = ["BodyFrameFeatures"]
