"""Known dynamics in the NeuralSDE interface, for closed-form known answers."""

from __future__ import annotations

import torch
from torch import nn

from sbrl._validation import check_positive_int


class BrownianMotionWithDrift(nn.Module):
    """``ds = mu dt + sigma dW`` in every coordinate, the action ignored: Brownian motion with drift.

    Its hitting probabilities are known in closed form (for ``mu < 0``, started at ``-d`` it ever
    reaches ``[0, inf)`` with probability ``exp(-2 |mu| d / sigma^2)``), which makes it the known
    answer of the barrier bounds; plugged into :class:`~sbrl.envs.SDEModelEnv` it is an exact
    model, and with another ``mu`` a deliberately wrong one.

    Args:
        mu (float): the drift. sigma (float >= 0): the diffusion.
        state_dim (int), action_dim (int): sizes. Default 1 and 1.

    Example:
        >>> sde = BrownianMotionWithDrift(-1.0, 0.5)
        >>> sde.drift(torch.zeros(3, 1), torch.zeros(3, 1)).squeeze(-1), sde.diffusion(torch.zeros(2, 1)).squeeze(-1)
        (tensor([-1., -1., -1.]), tensor([0.5000, 0.5000]))
    """

    def __init__(self, mu: float, sigma: float, state_dim: int = 1, action_dim: int = 1):
        super().__init__()
        if not sigma >= 0:
            raise ValueError(f"sigma={sigma!r} is invalid: expected a number >= 0.")
        self.mu, self.sigma = float(mu), float(sigma)
        self.state_dim, self.action_dim = check_positive_int("state_dim", state_dim), check_positive_int("action_dim", action_dim)

    def drift(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.full_like(state, self.mu)

    def diffusion(self, state: torch.Tensor) -> torch.Tensor:
        return torch.full_like(state, self.sigma)


__all__ = ["BrownianMotionWithDrift"]
