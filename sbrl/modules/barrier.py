"""The soft barrier B: S -> (0, 1), an MLP with a sigmoid output over box-normalised states."""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from sbrl._validation import check_bool, check_last_dim, check_positive_int

if TYPE_CHECKING:  # a type hint only: sbrl.envs imports sbrl.modules, not the other way round
    from sbrl.envs.safety_spec import SafetySpec


class BarrierNetwork(nn.Module):
    """``B(s) = sigmoid(MLP(clamp((s - center) / half_width, -1, 1)))``, shape ``(*batch, 1)``, values in (0, 1).

    The normalising box (``low``, ``high``) is kept in buffers, so checkpoints carry it.

    Args:
        low, high (tensor-like): the box the inputs are normalised by (coordinates of zero width get
            a half-width of ``1e-3``).
        hidden (int): width. Default 64.
        depth (int): hidden layers. Default 3.
        activation (type): activation class. Default ``nn.Softplus`` (the authors' choice).
        unsafe_set (StateSet, optional): pin ``B = 1`` on this set (see :class:`SoftBarrier`).
    """

    def __init__(self, low, high, hidden: int = 64, depth: int = 3, activation: type[nn.Module] = nn.Softplus, unsafe_set=None):
        super().__init__()
        self.pin(unsafe_set)
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or not bool(torch.isfinite(low).all() and torch.isfinite(high).all() and (low <= high).all()):
            raise ValueError(f"the barrier's box needs finite low <= high of equal length, got {low.tolist()} and {high.tolist()}.")
        self.state_dim = low.numel()
        self.register_buffer("center", (low + high) / 2)
        self.register_buffer("half_width", ((high - low) / 2).clamp_min(1e-3))
        self.mlp = MLP(
            in_features=self.state_dim,
            out_features=1,
            num_cells=[check_positive_int("hidden", hidden)] * check_positive_int("depth", depth, allow_zero=True),
            activation_class=activation,
        )

    def pin(self, unsafe_set) -> None:
        """Pin ``B = 1`` on ``unsafe_set`` (``None``: no pinning). The set is not part of the state_dict."""
        # a plain attribute, not a submodule: the set belongs to the task, not to the learned weights
        object.__setattr__(self, "unsafe_set", unsafe_set)

    def logit(self, state: torch.Tensor) -> torch.Tensor:
        """The pre-sigmoid output (the pin on Su is not applied), of the state clamped to the box.

        Outside the box (S) B takes its value at the nearest point of the box: a learned barrier is
        only trained on S, and its linear extrapolation is unbounded (far from S it blew up the
        policy's -log(1 - B) term on cartpole; ``tests/test_train.py`` keeps that run as a regression).
        """
        return self.mlp(((state - self.center) / self.half_width).clamp(-1.0, 1.0))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        b = torch.sigmoid(self.logit(state))
        if self.unsafe_set is not None:
            b = torch.where(self.unsafe_set.contains(state).unsqueeze(-1), torch.ones_like(b), b)
        return b


class SoftBarrier(TensorDictModule):
    """The soft barrier as a TensorDict module: ``observation`` -> ``barrier`` (keys configurable).

    Contract: ``B(s)`` lies in (0, 1); it is trained (see :class:`~sbrl.objectives.BarrierLoss`) to
    be small on S0, near 1 on Su and a supermartingale along the model's dynamics, so that
    ``max B on S0 / min B on Su`` bounds the probability of ever entering Su. :meth:`value` is the
    same function on plain tensors (what the losses call, without TensorDict overhead).

    With ``unsafe_set`` given (``from_spec(spec, pin_unsafe=True)``), B is 1 on Su by construction
    (lam_u = 1): the unsafe term of the loss vanishes, the supermartingale condition counts next
    states in Su as 1 (the stopped process), and the bound is ``max B on S0`` alone, with no
    trade-off between a small B on S0 and a large one on Su for the optimiser to balance.

    Args:
        state_dim (int): size of the state.
        low, high (tensor-like): the normalising box, usually that of the state space S.
        hidden, depth, activation: the MLP (defaults 64, 3, ``nn.Softplus``).
        in_key, out_key (NestedKey): TensorDict keys. Defaults ``"observation"`` and ``"barrier"``.

    Example:
        >>> from tensordict import TensorDict
        >>> from sbrl.envs import make
        >>> barrier = SoftBarrier.from_spec(make("sde2d").safety_spec, hidden=16)
        >>> barrier(TensorDict({"observation": torch.zeros(5, 2)}, [5]))["barrier"].shape
        torch.Size([5, 1])
        >>> bool(((barrier.value(torch.randn(7, 2)) > 0) & (barrier.value(torch.randn(7, 2)) < 1)).all())
        True
    """

    def __init__(
        self,
        state_dim: int,
        low,
        high,
        hidden: int = 64,
        depth: int = 3,
        activation: type[nn.Module] = nn.Softplus,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "barrier",
        unsafe_set=None,
    ):
        net = BarrierNetwork(low, high, hidden=hidden, depth=depth, activation=activation, unsafe_set=unsafe_set)
        if net.state_dim != check_positive_int("state_dim", state_dim):
            raise ValueError(f"the barrier's box has {net.state_dim} coordinates but state_dim={state_dim}.")
        super().__init__(net, in_keys=[in_key], out_keys=[out_key])
        self.state_dim = net.state_dim

    @classmethod
    def from_spec(cls, spec: SafetySpec, pin_unsafe: bool = False, **kwargs) -> "SoftBarrier":
        """A barrier normalised by the box of the spec's state space S (pinned to 1 on its Su with ``pin_unsafe``).

        Example:
            >>> from sbrl.envs import make
            >>> spec = make("sde2d").safety_spec
            >>> barrier = SoftBarrier.from_spec(spec, pin_unsafe=True, hidden=8)
            >>> barrier.value(torch.tensor([[-0.5, 1.5], [0.0, 0.0]])).squeeze(-1)[0].item()
            1.0
        """
        low, high = spec.state_box()
        return cls(spec.state_dim, low, high, unsafe_set=spec.unsafe_set if check_bool("pin_unsafe", pin_unsafe) else None, **kwargs)

    @property
    def unsafe_set(self):
        """The set B is pinned to 1 on, or ``None``."""
        return self.module.unsafe_set

    def pinned_to(self, unsafe_set) -> "SoftBarrier":
        """A copy of this barrier (same weights) pinned to 1 on ``unsafe_set``."""
        out = copy.deepcopy(self)
        out.module.pin(unsafe_set)
        return out

    @property
    def net(self) -> BarrierNetwork:
        return self.module

    def logit(self, state: torch.Tensor) -> torch.Tensor:
        """The barrier's logit ``z`` (``B = sigmoid(z)`` off the pinned set), ``(*batch, 1)``."""
        check_last_dim("barrier input", state, self.state_dim)
        return self.module.logit(state)

    def neg_log_complement(self, state: torch.Tensor) -> torch.Tensor:
        """``-log(1 - B) = softplus(z)`` from the logit, ``(*batch, 1)``: equal to B where B is small, with a gradient where B saturates at 1 (the pin on Su is not applied)."""
        return torch.nn.functional.softplus(self.logit(state))

    def value(self, state: torch.Tensor) -> torch.Tensor:
        """``B(state)`` of shape ``(*batch, 1)`` from a ``(*batch, state_dim)`` tensor."""
        check_last_dim("barrier input", state, self.state_dim)
        return self.module(state)
