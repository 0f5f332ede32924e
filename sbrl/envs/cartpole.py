"""Cartpole balancing with a safety constraint on the cart position (the ``cartpole`` system)."""

from __future__ import annotations

import math

import torch

from sbrl._validation import check_bool
from sbrl.envs.safety_spec import NormReward, SafetySpec
from sbrl.envs.sets import Box, Point, Product
from sbrl.envs.system import ControlSystem


class Cartpole(ControlSystem):
    """State ``(x, theta, x_dot, theta_dot)``, theta from upright; action a horizontal force in [-20, 20].

    Cart mass, pole mass, pole length and g are 1. With ``d = 1 + sin^2 theta``:
    ``x_ddot = (u + sin (theta_dot^2 - cos)) / d`` and
    ``theta_ddot = (-u cos - theta_dot^2 cos sin + 2 sin) / d`` (the open-loop unstable upright pole).
    ``paper_code_dynamics=True`` flips the sign of theta_ddot, as the authors' code did (the upright
    pole is then stable without control); use it only to compare with the paper's numbers.

    dt = 0.1 s in 10 Euler substeps, horizon 100; noise ``0.03 sqrt(dt) N(0, 1)`` on x and theta
    once per control step.

    * S0: ``x in [-0.167, 0.033], theta in [-0.6, -0.5], x_dot = -0.35, theta_dot = 0.53``.
    * Su: ``x <= -0.75`` (margin ``-0.75 - x``).  S: ``x in [-3, 3]``, ``theta in [-pi, pi]``,
      velocities in ``[-5, 5]``.
    * Reward ``r = -||(x, theta)||_2``.

    Example:
        >>> Cartpole().dynamics(torch.zeros(1, 4), torch.tensor([[1.0]]))
        tensor([[ 0.,  0.,  1., -1.]])
    """

    name = "cartpole"
    angle_coordinates = (1,)  # theta

    def __init__(
        self,
        noise: float = 0.03,
        dt: float = 0.1,
        substeps: int = 10,
        horizon: int = 100,
        paper_code_dynamics: bool = False,
    ):
        spec = SafetySpec(
            state_dim=4,
            initial_set=Product(
                [Box([-0.167, -0.6], [0.033, -0.5], dims=(0, 1)), Point([-0.35, 0.53], dims=(2, 3))],
                state_dim=4,
            ),
            # The half-line x <= -0.75 (margin -0.75 - x), sampled where it meets S: x in [-3, -0.75].
            unsafe_set=Product([Box([-math.inf], [-0.75], dims=(0,), sample_low=[-3.0])], state_dim=4),
            state_space=Box([-3.0, -math.pi, -5.0, -5.0], [3.0, math.pi, 5.0, 5.0]),
            reward=NormReward(dims=(0, 1)),
        )
        super().__init__(
            state_dim=4,
            action_low=[-20.0],
            action_high=[20.0],
            dt=dt,
            substeps=substeps,
            horizon=horizon,
            noise_std=[noise, noise, 0.0, 0.0],
            noise_per_substep=False,
            safety_spec=spec,
            state_names=("x", "theta", "x_dot", "theta_dot"),
        )
        self.paper_code_dynamics = check_bool("paper_code_dynamics", paper_code_dynamics)

    def dynamics(self, state, action):
        theta, x_dot, theta_dot = state[..., 1], state[..., 2], state[..., 3]
        u = action[..., 0]
        sin, cos = torch.sin(theta), torch.cos(theta)
        d = 1.0 + sin * sin
        x_ddot = (u + sin * (theta_dot * theta_dot - cos)) / d
        theta_ddot = (-u * cos - theta_dot * theta_dot * cos * sin + 2.0 * sin) / d
        if self.paper_code_dynamics:
            theta_ddot = -theta_ddot
        return torch.stack((x_dot, theta_dot, x_ddot, theta_ddot), dim=-1)

    def kinematics(self, state):
        """``(x_dot, theta_dot, 0, 0)``: the cart and the pole move with their own velocities."""
        return torch.cat((state[..., 2:4], torch.zeros_like(state[..., 2:4])), dim=-1)

    def task_metrics(self, states: torch.Tensor) -> dict:
        """``cartpole_balance``: ``|theta|`` over the last 10 steps of each trajectory, and the share balanced (below 0.1 rad).

        Example:
            >>> states = torch.zeros(2, 101, 4)
            >>> states[1, -10:, 1] = 0.5
            >>> Cartpole().task_metrics(states)["cartpole_balance"]["balanced_share"]
            0.5
        """
        if states.ndim != 3 or states.shape[-1] != self.state_dim:
            raise ValueError(f"states has shape {tuple(states.shape)}; expected (episodes, T + 1, {self.state_dim}).")
        theta = states[:, -10:, 1].abs()
        return {"cartpole_balance": {
            "last10_abs_theta_mean": float(theta.mean()), "last10_abs_theta_max": float(theta.max()),
            "balanced_share": float((theta.amax(-1) < 0.1).float().mean()),
        }}
