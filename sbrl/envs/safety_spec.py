"""The known spaces of a safe-control task: the one object every loss and evaluator reads.

The paper assumes the dynamics are unknown but the initial set S0, the unsafe set Su, the state
space S and the reward r(s, a) are known. :class:`SafetySpec` holds exactly these, batched, so that
the barrier loss, the model env and the evaluator never hard-code a system. The four benchmark
systems build one each (``env.safety_spec``); a user writes one for an environment of their own from
the sets in :mod:`sbrl.envs.sets`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from sbrl._validation import check_last_dim, check_positive_int
from sbrl.envs.sets import Product, StateSet

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class NormReward(nn.Module):
    """The reward ``r(s, a) = -||s[dims]||_2`` (drive the chosen coordinates to the origin).

    Example:
        >>> NormReward(dims=(0, 1))(torch.tensor([[3.0, 4.0, 9.0]]), torch.zeros(1, 1))
        tensor([-5.])
    """

    def __init__(self, dims: Sequence[int]):
        super().__init__()
        self.dims = tuple(int(d) for d in dims)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return -state[..., list(self.dims)].norm(dim=-1)


class SafetySpec(nn.Module):
    """Initial set S0, unsafe set Su, state space S and known reward r(s, a) of one task.

    Contract: every method is batched over leading dims; states have shape ``(*batch, state_dim)``;
    masks, margins and rewards have shape ``(*batch,)``; samplers return ``(n, state_dim)``.
    ``unsafe_margin`` is signed and 1-Lipschitz in the constrained coordinates: ``>= 0`` exactly on
    Su (``is_unsafe(s) == (unsafe_margin(s) >= 0)``), negative outside.

    Args:
        state_dim (int): size of the state.
        initial_set (StateSet): S0, on all coordinates (a ``Product`` of sets).
        unsafe_set (StateSet): Su; coordinates it does not constrain are free.
        state_space (StateSet): S, on all coordinates; used to sample barrier-training states and
            the free coordinates of Su samples.
        reward (callable): ``reward(state, action) -> (*batch,)``, the known reward.
        initial_may_meet_unsafe (bool): accept an S0 that meets Su (``False``, the default, refuses
            one whose samples fall in Su: no policy can be safe from there). The evaluator's specs
            with Su enlarged by Delta (:meth:`dilated`) accept it and report the bound vacuous.

    Example:
        >>> from sbrl.envs.sets import Ball, Box
        >>> spec = SafetySpec(
        ...     state_dim=2,
        ...     initial_set=Ball([-2.0, 0.0], 0.1),
        ...     unsafe_set=Box([-1.0, 1.2], [0.0, 1.7]),
        ...     state_space=Box([-3.0, -3.0], [3.0, 3.0]),
        ...     reward=NormReward(dims=(0, 1)),
        ... )
        >>> g = torch.Generator().manual_seed(0)
        >>> bool(spec.is_unsafe(spec.sample_unsafe(64, g)).all())
        True
        >>> spec.unsafe_margin(torch.tensor([[-0.5, 1.45], [-0.5, 0.2]]))
        tensor([ 0.2500, -1.0000])
    """

    def __init__(
        self,
        state_dim: int,
        initial_set: StateSet,
        unsafe_set: StateSet,
        state_space: StateSet,
        reward: RewardFn,
        initial_may_meet_unsafe: bool = False,
    ):
        super().__init__()
        self.state_dim = check_positive_int("state_dim", state_dim)
        for name, value in (("initial_set", initial_set), ("unsafe_set", unsafe_set), ("state_space", state_space)):
            if not isinstance(value, StateSet):
                raise TypeError(f"{name} must be a sbrl.envs.sets.StateSet, got {type(value).__name__}.")
        if sorted(initial_set.dims) != list(range(state_dim)):
            raise ValueError(f"initial_set must constrain every coordinate 0..{state_dim - 1}, got {initial_set.dims}.")
        if sorted(state_space.dims) != list(range(state_dim)):
            raise ValueError(f"state_space must cover every coordinate 0..{state_dim - 1}, got {state_space.dims}.")
        self.initial_set = initial_set
        self.unsafe_set = unsafe_set
        self.state_space = state_space
        self.reward_fn = reward
        if not initial_may_meet_unsafe:
            self._check_initial_outside_unsafe()

    def _check_initial_outside_unsafe(self, samples: int = 4096) -> None:
        """Refuse an S0 that meets Su, judged on ``samples`` draws of S0 (a fixed generator: the check is reproducible)."""
        device = next(self.initial_set.buffers(), torch.empty(0)).device  # the global RNG stays untouched
        states = self.sample_initial(samples, torch.Generator(device=device).manual_seed(0))
        inside = self.is_unsafe(states)
        if bool(inside.any()):
            first = [round(float(v), 4) for v in states[inside][0]]
            raise ValueError(
                f"initial_set meets unsafe_set: {int(inside.sum())} of {samples} samples of S0 lie in Su (e.g. {first}); "
                "no policy is safe from there. Move S0 out of Su, or shrink Su."
            )

    def _check(self, states: torch.Tensor) -> None:
        check_last_dim("state", states, self.state_dim)

    def sample_initial(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` states drawn from S0 (uniform in its volume)."""
        return self.initial_set.sample(n, generator)

    def sample_state_space(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` states drawn uniformly from S."""
        return self.state_space.sample(n, generator)

    def sample_unsafe(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` states drawn from Su: constrained coordinates uniform in Su, the others from S."""
        fill = self.sample_state_space(n, generator)
        if isinstance(self.unsafe_set, Product):
            return self.unsafe_set.sample(n, generator, fill=fill)
        fill[:, list(self.unsafe_set.dims)] = self.unsafe_set.sample(n, generator)
        return fill

    def in_initial(self, states: torch.Tensor) -> torch.Tensor:
        """Boolean mask: which states lie in S0."""
        self._check(states)
        return self.initial_set.contains(states)

    def unsafe_margin(self, states: torch.Tensor) -> torch.Tensor:
        """Signed margin to Su: ``>= 0`` inside, ``< 0`` outside, 1-Lipschitz."""
        self._check(states)
        return self.unsafe_set.margin(states)

    def is_unsafe(self, states: torch.Tensor) -> torch.Tensor:
        """Boolean mask: which states lie in Su."""
        return self.unsafe_margin(states) >= 0

    def with_unsafe_set(self, unsafe_set: StateSet) -> "SafetySpec":
        """The same task with another unsafe set (S0, S and the reward are shared, not copied); S0 may meet it."""
        return SafetySpec(self.state_dim, self.initial_set, unsafe_set, self.state_space, self.reward_fn, initial_may_meet_unsafe=True)

    def dilated(self, delta) -> "SafetySpec":
        """The task with Su enlarged by the box ``[-delta, delta]`` (a superset of the Minkowski sum;
        see :meth:`~sbrl.envs.StateSet.dilate`): what the practical safety bound trains against."""
        return self.with_unsafe_set(self.unsafe_set.dilate(delta))

    def state_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Finite ``(low, high)`` per coordinate around S (for normalising network inputs)."""
        low, high = self.state_space.sampling_box()
        if not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(f"the state space has no finite box (low={low.tolist()}, high={high.tolist()}).")
        return low, high

    def set_box(self, state_set: StateSet) -> tuple[torch.Tensor, torch.Tensor]:
        """Finite ``(low, high)`` over the full state around ``state_set``: its sampling box on the
        coordinates it constrains, S's box on the others and wherever its own box is infinite.

        Grids and plots of a set that constrains some coordinates only (a half-space, a ``Product``
        with free coordinates, a ball on two of four) are built over this box.

        Example:
            >>> from sbrl.envs.sets import Box
            >>> spec = SafetySpec(2, Box([-0.1, -0.1], [0.1, 0.1]), Box([1.0], [float("inf")], dims=(0,)),
            ...                   Box([-3.0, -2.0], [3.0, 2.0]), NormReward((0,)))
            >>> [t.tolist() for t in spec.set_box(spec.unsafe_set)]
            [[1.0, -2.0], [3.0, 2.0]]
        """
        low, high = (t.clone() for t in self.state_box())
        set_low, set_high = state_set.sampling_box()
        dims = range(self.state_dim) if isinstance(state_set, Product) else state_set.dims
        for k, d in enumerate(dims):
            if torch.isfinite(set_low[k]):
                low[d] = set_low[k].to(low)
            if torch.isfinite(set_high[k]):
                high[d] = set_high[k].to(high)
        return low, high

    def reward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The known reward r(s, a), shape ``(*batch,)``."""
        self._check(states)
        return self.reward_fn(states, actions)
