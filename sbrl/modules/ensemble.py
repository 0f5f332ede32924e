"""An ensemble of neural SDEs whose members are evaluated together, in one batched call per layer."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
from torch import nn

from sbrl._validation import check_positive_int
from sbrl.modules.neural_sde import NeuralSDE


class EnsembleLinear(nn.Module):
    """``y_e = x_e W_e + b_e`` for ``E`` members at once: ``(E, N, in) -> (E, N, out)`` with one ``torch.baddbmm``.

    Each member is initialised as ``nn.Linear`` would be, independently.
    """

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def ensemble_mlp(members: int, in_features: int, out_features: int, hidden: int, depth: int, activation: type[nn.Module]) -> nn.Sequential:
    """An MLP of :class:`EnsembleLinear` layers (``depth`` hidden layers of ``hidden`` units), like TorchRL's ``MLP``."""
    sizes = [in_features] + [hidden] * depth + [out_features]
    layers: list[nn.Module] = []
    for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(EnsembleLinear(members, a, b))
        if k < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class NeuralSDEEnsemble(NeuralSDE):
    """``members`` neural SDEs with one shared normalisation, their networks stacked member-wise.

    Every layer holds all members' weights in one tensor (:class:`EnsembleLinear`), so a forward
    pass evaluates all members in one batched matrix product per layer: no Python loop over members.
    The members differ by their initial weights and, in :class:`~sbrl.objectives.SDEModelLoss`, by
    their bootstrap weights on the data.

    Which member answers a call:

    * :meth:`member_drift` / :meth:`member_diffusion` / :meth:`member_transition`: all of them, a
      leading member dimension ``(E, *batch, d)``;
    * :meth:`drift` / :meth:`diffusion` (the :class:`NeuralSDE` interface, what the model env
      integrates): inside :meth:`assigned` each state takes the member of its own entry of the
      index; without an assignment, the members' mean.

    :class:`~sbrl.envs.SDEModelEnv` draws the assignment (a member per imagined trajectory or per
    step) and combines the members' Gaussians where one is needed (:meth:`~sbrl.envs.SDEModelEnv.transition`).

    Args:
        state_dim, action_dim (int): sizes.
        members (int): the ensemble's size (>= 1). Default 5.
        **kwargs: :class:`NeuralSDE`'s (``hidden``, ``depth``, ``control_affine``, ``input_clip``, ...).

    Example:
        >>> sde = NeuralSDEEnsemble(2, 1, members=3, hidden=16, depth=1)
        >>> s, a = torch.zeros(4, 2), torch.zeros(4, 1)
        >>> sde.member_drift(s, a).shape
        torch.Size([3, 4, 2])
        >>> with sde.assigned(torch.tensor([0, 1, 2, 0])):
        ...     f = sde.drift(s, a)
        >>> torch.equal(f[0], f[3]), torch.equal(f, sde.member_drift(s, a)[[0, 1, 2, 0], range(4)])
        (True, True)
    """

    def __init__(self, state_dim: int, action_dim: int, members: int = 5, **kwargs):
        super().__init__(state_dim, action_dim, **kwargs)
        self.members = check_positive_int("members", members)
        hidden, depth = kwargs.get("hidden", 128), kwargs.get("depth", 3)
        activation = kwargs.get("activation", nn.SiLU)
        out = state_dim * (1 + action_dim) if self.control_affine else state_dim
        features = self.state_features
        drift_in = self.network_features if self.control_affine else self.network_features + action_dim
        self.drift_net = ensemble_mlp(members, drift_in, out, hidden, depth, activation)
        self.drift_skip = EnsembleLinear(members, features + action_dim, state_dim)
        self.diffusion_net = ensemble_mlp(
            members, self.diffusion_features, state_dim, kwargs.get("diffusion_hidden", 64), kwargs.get("diffusion_depth", 2), activation
        )
        self._mask_linear_path()
        self._index: torch.Tensor | None = None

    # -- all members ---------------------------------------------------------------------------
    def _stacked(self, x: torch.Tensor) -> torch.Tensor:
        """``(*batch, k)`` -> ``(E, N, k)``: every member sees every state."""
        return x.reshape(1, -1, x.shape[-1]).expand(self.members, -1, -1)

    def _inputs(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The networks' inputs, stacked for every member: ``(E, N, k)`` each."""
        s, a = super()._inputs(state, action)
        return self._stacked(s), self._stacked(a.expand(*state.shape[:-1], -1))

    def member_drift(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every member's ``f(s, a)``, ``(E, *batch, state_dim)``."""
        batch = state.shape[:-1]
        raw = self._network_drift(*self._inputs(state, action))
        return self._prior(state) + self._from_frame(state, self._denormalized(raw).reshape(self.members, *batch, self.state_dim))

    def member_diffusion(self, state: torch.Tensor) -> torch.Tensor:
        """Every member's ``g(s)``, ``(E, *batch, state_dim)``."""
        if self.deterministic:
            return torch.zeros(self.members, *state.shape, device=state.device, dtype=state.dtype)
        return self._diffusion_of(self.diffusion_net(self._stacked(self._diffusion_input(state)))).reshape(self.members, *state.shape)

    def member_transition(self, state: torch.Tensor, action: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's Euler step Gaussian: means and stds ``(E, *batch, state_dim)``."""
        return state + self.member_drift(state, action) * dt, self.member_diffusion(state) * math.sqrt(dt)

    # -- one member per state (the NeuralSDE interface) ----------------------------------------
    @contextlib.contextmanager
    def assigned(self, index: torch.Tensor) -> Iterator[None]:
        """Within the block, :meth:`drift` and :meth:`diffusion` of a state batch ``(*batch, d)`` use member ``index`` ``(*batch,)``."""
        index = torch.as_tensor(index, dtype=torch.long)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= self.members):
            raise ValueError(f"member indices must lie in [0, {self.members}), got {index.min().item()}..{index.max().item()}.")
        previous, self._index = self._index, index
        try:
            yield
        finally:
            self._index = previous

    @property
    def assignment(self) -> torch.Tensor | None:
        """The member index in force (inside :meth:`assigned`), else ``None``."""
        return self._index

    def _pick(self, per_member: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        if self._index is None:
            return per_member.mean(0)
        if tuple(self._index.shape) != tuple(batch):
            raise ValueError(f"the member assignment has shape {tuple(self._index.shape)}, but the states have batch shape {tuple(batch)}.")
        flat = per_member.reshape(self.members, -1, per_member.shape[-1])
        rows = torch.arange(flat.shape[1], device=flat.device)
        return flat[self._index.reshape(-1).to(flat.device), rows].reshape(*batch, per_member.shape[-1])

    def drift(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._pick(self.member_drift(state, action), state.shape[:-1])

    def diffusion(self, state: torch.Tensor) -> torch.Tensor:
        return self._pick(self.member_diffusion(state), state.shape[:-1])


__all__ = ["EnsembleLinear", "NeuralSDEEnsemble", "ensemble_mlp"]
