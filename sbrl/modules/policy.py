"""A deterministic policy squashed into the action bounds, as a TensorDict module."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from sbrl._validation import check_positive_int


class BoundedMLP(nn.Module):
    """``a = mid + half * tanh(MLP(s))``: an MLP whose output lies inside ``[low, high]``.

    Args:
        state_dim (int): input size.
        action_low, action_high (tensor-like): the action bounds (buffers).
        hidden (int): width. Default 64.
        depth (int): hidden layers (0: a linear policy). Default 2.
        activation (type): activation class. Default ``nn.ReLU``.
    """

    def __init__(self, state_dim: int, action_low, action_high, hidden: int = 64, depth: int = 2, activation: type[nn.Module] = nn.ReLU):
        super().__init__()
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or not bool((low < high).all()):
            raise ValueError(f"action bounds need low < high of equal length, got {low.tolist()} and {high.tolist()}.")
        self.register_buffer("action_mid", (low + high) / 2)
        self.register_buffer("action_half", (high - low) / 2)
        self.mlp = MLP(
            in_features=check_positive_int("state_dim", state_dim),
            out_features=low.numel(),
            num_cells=[check_positive_int("hidden", hidden)] * check_positive_int("depth", depth, allow_zero=True),
            activation_class=activation,
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.action_mid + self.action_half * torch.tanh(self.mlp(state))


class DeterministicPolicy(TensorDictModule):
    """``observation`` -> ``action`` through a :class:`BoundedMLP` (keys configurable).

    Its evaluation mode is the same function: no exploration noise is hidden inside (add one with
    a TorchRL exploration module, e.g. ``AdditiveGaussianModule``, for data collection).

    Args:
        state_dim (int): size of the state.
        action_low, action_high (tensor-like): the action bounds.
        hidden, depth, activation: the MLP (defaults 64, 2, ``nn.ReLU``).
        in_key, out_key (NestedKey): defaults ``"observation"`` and ``"action"``.
        features (nn.Module, optional): a fixed map of the state the MLP reads instead of the state
            itself (its ``out_features`` sets the MLP's input size), e.g.
            :class:`~sbrl.control.BodyFrameFeatures`.

    Example:
        >>> from tensordict import TensorDict
        >>> from sbrl.envs import make
        >>> policy = DeterministicPolicy.from_env(make("rocket"), hidden=16)
        >>> action = policy(TensorDict({"observation": torch.randn(4, 13)}, [4]))["action"]
        >>> action.shape, bool((action.abs() <= 20).all())
        (torch.Size([4, 3]), True)
    """

    def __init__(
        self,
        state_dim: int,
        action_low,
        action_high,
        hidden: int = 64,
        depth: int = 2,
        activation: type[nn.Module] = nn.ReLU,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        features: nn.Module | None = None,
    ):
        inputs = state_dim if features is None else check_positive_int("features.out_features", getattr(features, "out_features", 0))
        net = BoundedMLP(inputs, action_low, action_high, hidden=hidden, depth=depth, activation=activation)
        if features is not None:
            net = nn.Sequential(features, net)
        super().__init__(net, in_keys=[in_key], out_keys=[out_key])

    @classmethod
    def from_env(cls, env, **kwargs) -> "DeterministicPolicy":
        """A policy with the state size and action bounds of ``env`` (a real or a model env)."""
        spec = env.action_spec
        low, high = spec.space.low, spec.space.high
        batch_dims = len(env.batch_size)
        low = low.reshape(-1, low.shape[-1])[0] if batch_dims else low
        high = high.reshape(-1, high.shape[-1])[0] if batch_dims else high
        state_dim = env.observation_spec["observation"].shape[-1]
        return cls(state_dim, low.cpu(), high.cpu(), **kwargs).to(env.device)
