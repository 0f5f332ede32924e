"""The 2D SDE of Prajna et al. (2004), as given in the paper (the ``sde2d`` system)."""

from __future__ import annotations

import torch

from sbrl.envs.safety_spec import NormReward, SafetySpec
from sbrl.envs.sets import Ball, Box
from sbrl.envs.system import ControlSystem


class SDE2D(ControlSystem):
    """``ds1 = a1 s2 dt``, ``ds2 = (u - a2 s1^3) dt + sigma dW`` with a scalar action u in [-5, 5].

    Noise enters s2 only, at every Euler–Maruyama substep (a true SDE). dt = 0.06 s split into 6
    substeps of 0.01 s; horizon 100 steps (6 s).

    * S0: the disk ``(s1 + 2)^2 + s2^2 <= 0.01`` (radius 0.1; the paper prints ``+ s2``), uniform.
    * Su: the box ``s1 in [-1, 0], s2 in [1.2, 1.7]``.  S: the box ``[-3, 3]^2``.
    * Reward ``r = -||s||_2``.

    Args:
        drift_coupling (float): a1, default 0.8.
        cubic_coefficient (float): a2, default 0.3.
        noise (float): sigma, default 0.2.
        dt, substeps, horizon: the time grid (defaults above).

    Example:
        >>> system = SDE2D()
        >>> system.dynamics(torch.tensor([[1.0, 2.0]]), torch.tensor([[0.5]]))
        tensor([[1.6000, 0.2000]])
    """

    name = "sde2d"

    def __init__(
        self,
        drift_coupling: float = 0.8,
        cubic_coefficient: float = 0.3,
        noise: float = 0.2,
        dt: float = 0.06,
        substeps: int = 6,
        horizon: int = 100,
    ):
        spec = SafetySpec(
            state_dim=2,
            initial_set=Ball([-2.0, 0.0], 0.1),
            unsafe_set=Box([-1.0, 1.2], [0.0, 1.7]),
            state_space=Box([-3.0, -3.0], [3.0, 3.0]),
            reward=NormReward(dims=(0, 1)),
        )
        super().__init__(
            state_dim=2,
            action_low=[-5.0],
            action_high=[5.0],
            dt=dt,
            substeps=substeps,
            horizon=horizon,
            noise_std=[0.0, noise],
            noise_per_substep=True,
            safety_spec=spec,
            state_names=("s1", "s2"),
        )
        self.drift_coupling = float(drift_coupling)
        self.cubic_coefficient = float(cubic_coefficient)

    def dynamics(self, state, action):
        s1, s2 = state[..., 0], state[..., 1]
        return torch.stack(
            (self.drift_coupling * s2, action[..., 0] - self.cubic_coefficient * s1**3), dim=-1
        )
