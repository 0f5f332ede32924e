"""The CMDP baselines' networks: a Gaussian policy squashed to the action bounds and value critics."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from sbrl._validation import check_positive_int


class BoxNormalizedMLP(nn.Module):
    """``MLP((x - center) / half_width)`` with ``x = features(s)`` (or ``s``): an MLP over inputs normalised by a known box (buffers).

    Args:
        low, high (tensor-like): the box of S (:meth:`~sbrl.envs.SafetySpec.state_box`).
        out_features (int): the output size.
        hidden, depth, activation: the MLP (defaults 64, 2, ``nn.Tanh``).
        features (nn.Module, optional): a fixed map of the state (e.g. :class:`~sbrl.control.BodyFrameFeatures`)
            with ``out_features`` and ``box(low, high) -> (low, high)``, the box its outputs stay in
            when the state stays in ``[low, high]``; the MLP reads the features normalised by that box.

    Example:
        >>> net = BoxNormalizedMLP([-2.0, 0.0], [2.0, 10.0], out_features=1, hidden=8)
        >>> net(torch.tensor([[0.0, 5.0]])).shape, net.center.tolist(), net.half_width.tolist()
        (torch.Size([1, 1]), [0.0, 5.0], [2.0, 5.0])
    """

    def __init__(self, low, high, out_features: int, hidden: int = 64, depth: int = 2, activation: type[nn.Module] = nn.Tanh,
                 features: nn.Module | None = None):
        super().__init__()
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        self.features = features
        if features is not None:
            if not (hasattr(features, "out_features") and callable(getattr(features, "box", None))):
                raise TypeError(f"features={type(features).__name__} needs out_features and box(low, high); "
                                "see sbrl.control.BodyFrameFeatures.")
            low, high = (torch.as_tensor(b, dtype=torch.float32).reshape(-1) for b in features.box(low, high))
            if low.numel() != features.out_features:
                raise ValueError(f"features.box gave {low.numel()} bounds for {features.out_features} features.")
        self.register_buffer("center", (low + high) / 2)
        self.register_buffer("half_width", ((high - low) / 2).clamp_min(1e-3))
        self.mlp = MLP(in_features=low.numel(), out_features=out_features,
                       num_cells=[check_positive_int("hidden", hidden)] * check_positive_int("depth", depth), activation_class=activation)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        x = state if self.features is None else self.features(state)
        return self.mlp((x - self.center) / self.half_width)


def _bounds(env) -> tuple[torch.Tensor, torch.Tensor]:
    space = env.action_spec.space
    low, high = space.low, space.high
    return low.reshape(-1, low.shape[-1])[0], high.reshape(-1, high.shape[-1])[0]


def make_gaussian_actor(env, hidden: int = 64, depth: int = 2, init_scale: float = 0.5, features: nn.Module | None = None) -> ProbabilisticActor:
    """A TorchRL ``ProbabilisticActor`` with a ``TanhNormal`` inside the action bounds of ``env``.

    The log-scale is a state-independent parameter (as in OmniSafe's PPO), started at
    ``log(init_scale)``. In deterministic exploration mode (the evaluator's) the action is the
    squashed mean. ``features``: what the MLP reads instead of the state (:class:`BoxNormalizedMLP`).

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
    net = BoxNormalizedMLP(state_low, state_high, action_dim, hidden, depth, features=features)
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


def make_value_network(env, hidden: int = 64, depth: int = 2, out_key: str = "state_value", features: nn.Module | None = None) -> ValueOperator:
    """A critic ``observation -> out_key`` (``state_value`` for the reward, ``cost_value`` for the cost; ``features`` as the actor's)."""
    state_low, state_high = env.safety_spec.state_box()
    return ValueOperator(BoxNormalizedMLP(state_low, state_high, 1, hidden, depth, features=features), in_keys=["observation"], out_keys=[out_key])


__all__ = ["BoxNormalizedMLP", "make_gaussian_actor", "make_value_network"]
