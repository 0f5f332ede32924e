"""The CMDP baselines' networks: a Gaussian policy squashed to the action bounds and value critics."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from sbrl._validation import check_positive_int


class BoxNormalizedMLP(nn.Module):
    """``MLP((s - center) / half_width)``: an MLP over states normalised by the box of S (buffers)."""

    def __init__(self, low, high, out_features: int, hidden: int = 64, depth: int = 2, activation: type[nn.Module] = nn.Tanh):
        super().__init__()
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        self.register_buffer("center", (low + high) / 2)
        self.register_buffer("half_width", ((high - low) / 2).clamp_min(1e-3))
        self.mlp = MLP(in_features=low.numel(), out_features=out_features,
                       num_cells=[check_positive_int("hidden", hidden)] * check_positive_int("depth", depth), activation_class=activation)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp((state - self.center) / self.half_width)


def _bounds(env) -> tuple[torch.Tensor, torch.Tensor]:
    space = env.action_spec.space
    low, high = space.low, space.high
    return low.reshape(-1, low.shape[-1])[0], high.reshape(-1, high.shape[-1])[0]


def make_gaussian_actor(env, hidden: int = 64, depth: int = 2, init_scale: float = 0.5) -> ProbabilisticActor:
    """A TorchRL ``ProbabilisticActor`` with a ``TanhNormal`` inside the action bounds of ``env``.

    The log-scale is a state-independent parameter (as in OmniSafe's PPO), started at
    ``log(init_scale)``. In deterministic exploration mode (the evaluator's) the action is the
    squashed mean.

    Example:
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from sbrl.envs import make
        >>> env = make("rocket", batch_size=4, seed=0)
        >>> actor = make_gaussian_actor(env, hidden=16)
        >>> td = actor(env.reset())
        >>> bool((td["action"].abs() <= 20).all()), "action_log_prob" in td.keys()
        (True, True)
    """
    low, high = _bounds(env)
    state_low, state_high = env.safety_spec.state_box()
    action_dim = low.numel()
    net = BoxNormalizedMLP(state_low, state_high, action_dim, hidden, depth)
    module = TensorDictModule(_LocScale(net, action_dim, init_scale), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high}, return_log_prob=True,
    )


class _LocScale(nn.Module):
    def __init__(self, net: nn.Module, action_dim: int, init_scale: float):
        super().__init__()
        self.net = net
        self.log_scale = nn.Parameter(torch.full((action_dim,), float(torch.log(torch.tensor(init_scale)))))

    def forward(self, state: torch.Tensor):
        loc = self.net(state)
        return loc, self.log_scale.clamp(-5.0, 2.0).exp().expand_as(loc)


def make_value_network(env, hidden: int = 64, depth: int = 2, out_key: str = "state_value") -> ValueOperator:
    """A critic ``observation -> out_key`` (``state_value`` for the reward, ``cost_value`` for the cost)."""
    state_low, state_high = env.safety_spec.state_box()
    return ValueOperator(BoxNormalizedMLP(state_low, state_high, 1, hidden, depth), in_keys=["observation"], out_keys=[out_key])


__all__ = ["BoxNormalizedMLP", "make_gaussian_actor", "make_value_network"]
