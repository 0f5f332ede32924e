"""Batched sets of states: the building blocks of a :class:`~sbrl.envs.SafetySpec`.

A set lives on some coordinates (``dims``) of the state. Every set can

* ``contains(states)``: a boolean mask over the batch;
* ``margin(states)``: a signed, 1-Lipschitz, distance-like value, ``>= 0`` inside the set and
  ``< 0`` outside (so ``contains(s) == (margin(s) >= 0)``);
* ``sample(n, generator)``: ``n`` points of the set, uniform in its volume, as an ``(n, len(dims))``
  tensor;
* ``sampling_box()``: a finite box ``(low, high)`` around the points ``sample`` draws (for input
  normalisation);
* ``dilate(delta)``: a set that contains the Minkowski sum of the set with the box
  ``[-delta, delta]`` (``delta`` per state coordinate). It is exact for boxes and points (a box) and
  for products of exact members, and a superset elsewhere (a ball grows by ``||delta[dims]||_2``, a
  sphere's tolerance likewise): conservative, never optimistic. Margins stay 1-Lipschitz.

:class:`Product` combines sets on disjoint coordinates into one set on the full state (its margin
is the minimum of the members' margins, the margin of an intersection); coordinates that no member
constrains are free, and its ``sample`` fills them from a ``fill`` tensor (for example samples of the
state space).

All sets are ``nn.Module``s whose constants are buffers, so ``.to(device)`` moves them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from sbrl._validation import check_last_dim, check_positive_int


def _as_buffer(values, name: str) -> torch.Tensor:
    tensor = torch.as_tensor(values, dtype=torch.float32).reshape(-1)
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name}={values!r} holds NaN or inf; expected finite numbers.")
    return tensor


def _rand(n: int, d: int, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    return torch.rand(n, d, generator=generator, device=like.device, dtype=like.dtype)


def _randn(n: int, d: int, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    return torch.randn(n, d, generator=generator, device=like.device, dtype=like.dtype)


class StateSet(nn.Module):
    """A set over the coordinates ``dims`` of the state. Subclasses define the three methods.

    Args:
        dims (sequence of int): the state coordinates the set constrains.
    """

    def __init__(self, dims: Sequence[int]):
        super().__init__()
        dims = tuple(int(d) for d in dims)
        if len(dims) == 0 or len(set(dims)) != len(dims) or min(dims) < 0:
            raise ValueError(f"dims={dims!r} is invalid: expected distinct non-negative indices.")
        self.dims = dims

    def _select(self, states: torch.Tensor) -> torch.Tensor:
        if states.ndim == 0 or states.shape[-1] <= max(self.dims):
            raise ValueError(
                f"states of shape {tuple(states.shape)} are too small for a set on dims "
                f"{self.dims}; expected shape (*batch, state_dim) with state_dim > {max(self.dims)}."
            )
        return states[..., list(self.dims)]

    def contains(self, states: torch.Tensor) -> torch.Tensor:
        """Boolean mask of shape ``states.shape[:-1]``: which states lie in the set."""
        return self.margin(states) >= 0

    def margin(self, states: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def sampling_box(self) -> tuple[torch.Tensor, torch.Tensor]:  # pragma: no cover - abstract
        """Finite ``(low, high)`` over ``dims`` that contain every sample."""
        raise NotImplementedError

    def dilate(self, delta) -> "StateSet":  # pragma: no cover - abstract
        """A superset of the Minkowski sum with the box ``[-delta, delta]`` (``delta`` per state coordinate)."""
        raise NotImplementedError

    def _delta(self, delta) -> torch.Tensor:
        """``delta[dims]`` as a float tensor, checked to be finite and non-negative."""
        delta = torch.as_tensor(delta, dtype=torch.float32).reshape(-1)
        if delta.numel() <= max(self.dims) or not bool(torch.isfinite(delta).all() and (delta >= 0).all()):
            raise ValueError(
                f"delta={delta.tolist()} is invalid: expected finite values >= 0, one per state "
                f"coordinate (at least {max(self.dims) + 1})."
            )
        return delta[list(self.dims)]


class Box(StateSet):
    """The axis-aligned box ``low <= s[dims] <= high``; a bound may be infinite (a half-space).

    A box with an infinite bound samples from ``[sample_low, sample_high]`` instead (for example
    the part of a half-space inside the state space).

    Example:
        >>> box = Box(low=[-1.0, 1.2], high=[0.0, 1.7], dims=(0, 1))
        >>> box.contains(torch.tensor([[-0.5, 1.5], [0.5, 1.5]]))
        tensor([ True, False])
        >>> box.sample(4).shape
        torch.Size([4, 2])
        >>> left = Box([-float("inf")], [-0.75], sample_low=[-3.0])
        >>> left.margin(torch.tensor([[-10.0], [0.25]]))
        tensor([ 9.2500, -1.0000])
    """

    def __init__(self, low, high, dims: Sequence[int] | None = None, sample_low=None, sample_high=None):
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or low.isnan().any() or high.isnan().any() or not bool((low <= high).all()):
            raise ValueError(f"Box needs low <= high of equal length, got low={low.tolist()}, high={high.tolist()}.")
        super().__init__(range(low.numel()) if dims is None else dims)
        if len(self.dims) != low.numel():
            raise ValueError(f"Box has {low.numel()} bounds but dims={self.dims} names {len(self.dims)} coordinates.")
        s_low = low if sample_low is None else _as_buffer(sample_low, "sample_low")
        s_high = high if sample_high is None else _as_buffer(sample_high, "sample_high")
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("sample_low", s_low)
        self.register_buffer("sample_high", s_high)

    def margin(self, states):
        x = self._select(states)
        return torch.minimum(x - self.low, self.high - x).amin(-1)

    def sample(self, n, generator=None):
        n = check_positive_int("n", n, allow_zero=True)
        if not bool(torch.isfinite(self.sample_low).all() and torch.isfinite(self.sample_high).all()):
            raise ValueError(
                "this Box has an infinite bound; give finite sample_low/sample_high to sample from it."
            )
        span = self.sample_high - self.sample_low
        return self.sample_low + span * _rand(n, self.low.numel(), generator, self.low)

    def sampling_box(self):
        return self.sample_low.clone(), self.sample_high.clone()

    def dilate(self, delta):
        """The exact Minkowski sum: each finite side moves out by ``delta``.

        Example:
            >>> Box([-1.0, 1.2], [0.0, 1.7]).dilate([0.1, 0.2]).low
            tensor([-1.1000,  1.0000])
        """
        d = self._delta(delta).to(self.low)
        return Box(self.low - d, self.high + d, dims=self.dims, sample_low=self.sample_low - d, sample_high=self.sample_high + d)


class Ball(StateSet):
    """The closed Euclidean ball ``||s[dims] - center|| <= radius``, sampled uniformly in volume.

    Example:
        >>> disk = Ball(center=[-2.0, 0.0], radius=0.1)
        >>> bool(disk.contains(disk.sample(100)).all())
        True
    """

    def __init__(self, center, radius: float, dims: Sequence[int] | None = None):
        center = _as_buffer(center, "center")
        if not float(radius) > 0:
            raise ValueError(f"radius={radius!r} is invalid: expected a positive number.")
        super().__init__(range(center.numel()) if dims is None else dims)
        if len(self.dims) != center.numel():
            raise ValueError(f"Ball center has {center.numel()} entries but dims={self.dims}.")
        self.register_buffer("center", center)
        self.radius = float(radius)

    def margin(self, states):
        return self.radius - (self._select(states) - self.center).norm(dim=-1)

    def sample(self, n, generator=None):
        n = check_positive_int("n", n, allow_zero=True)
        d = self.center.numel()
        direction = _randn(n, d, generator, self.center)
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        # r = R * U^(1/d) is uniform by volume; shrink by a hair so samples stay inside in float32.
        radius = self.radius * (1 - 1e-6) * _rand(n, 1, generator, self.center) ** (1.0 / d)
        return self.center + radius * direction

    def sampling_box(self):
        return self.center - self.radius, self.center + self.radius

    def dilate(self, delta):
        """A superset of the Minkowski sum: the ball of radius ``radius + ||delta[dims]||_2``.

        Example:
            >>> Ball([5.0, 0.0], 1.0).dilate([0.3, 0.4]).radius
            1.5
        """
        return Ball(self.center, self.radius + float(self._delta(delta).norm()), dims=self.dims)


class Point(StateSet):
    """A single point (a set of measure zero): ``contains`` allows an absolute tolerance ``atol``.

    The margin is ``atol - max|s[dims] - value|``.

    Example:
        >>> Point([0.0, 0.0], dims=(2, 3)).sample(2)
        tensor([[0., 0.],
                [0., 0.]])
    """

    def __init__(self, value, dims: Sequence[int] | None = None, atol: float = 1e-5):
        value = _as_buffer(value, "value")
        super().__init__(range(value.numel()) if dims is None else dims)
        if len(self.dims) != value.numel():
            raise ValueError(f"Point has {value.numel()} entries but dims={self.dims}.")
        self.register_buffer("value", value)
        self.atol = float(atol)

    def margin(self, states):
        return self.atol - (self._select(states) - self.value).abs().amax(-1)

    def sample(self, n, generator=None):
        n = check_positive_int("n", n, allow_zero=True)
        return self.value.expand(n, -1).clone()

    def sampling_box(self):
        return self.value.clone(), self.value.clone()

    def dilate(self, delta):
        """The exact Minkowski sum of the tolerance box: a :class:`Box` of half-width ``atol + delta``."""
        d = self._delta(delta).to(self.value) + self.atol
        return Box(self.value - d, self.value + d, dims=self.dims)


class UnitSphere(StateSet):
    """Unit vectors (for example quaternions), sampled uniformly on the sphere.

    ``contains`` accepts ``| ||s[dims]|| - 1 | <= atol``; margin ``atol - | ||s[dims]|| - 1 |``.
    """

    def __init__(self, dims: Sequence[int], atol: float = 1e-4):
        super().__init__(dims)
        self.atol = float(atol)
        self.register_buffer("_like", torch.zeros(()))

    def margin(self, states):
        return self.atol - (self._select(states).norm(dim=-1) - 1).abs()

    def sample(self, n, generator=None):
        n = check_positive_int("n", n, allow_zero=True)
        x = _randn(n, len(self.dims), generator, self._like)
        return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def sampling_box(self):
        ones = torch.ones(len(self.dims), device=self._like.device, dtype=self._like.dtype)
        return -ones, ones

    def dilate(self, delta):
        """A superset of the Minkowski sum: the shell tolerance grows by ``||delta[dims]||_2``."""
        return UnitSphere(self.dims, atol=self.atol + float(self._delta(delta).norm()))


class Product(StateSet):
    """The set of full states whose coordinates satisfy every member set (members on disjoint dims).

    Args:
        members (sequence of StateSet): sets on disjoint coordinates.
        state_dim (int): the size of the full state.

    Example:
        >>> s0 = Product([Ball([10.0, -8.0], 0.1, dims=(0, 1)), Point([0.0], dims=(2,))], state_dim=3)
        >>> x = s0.sample(5, fill=torch.full((5, 3), 7.0))
        >>> x.shape, bool(s0.contains(x).all())
        (torch.Size([5, 3]), True)
    """

    def __init__(self, members: Sequence[StateSet], state_dim: int):
        dims = [d for m in members for d in m.dims]
        if len(dims) != len(set(dims)):
            raise ValueError(f"Product members must constrain disjoint coordinates, got dims {dims}.")
        super().__init__(dims)
        self.state_dim = check_positive_int("state_dim", state_dim)
        if max(dims) >= self.state_dim:
            raise ValueError(f"Product members use coordinate {max(dims)} but state_dim={state_dim}.")
        self.members = nn.ModuleList(members)
        self.register_buffer("_like", torch.zeros(()))

    def margin(self, states):
        check_last_dim("states", states, self.state_dim)
        return torch.stack([m.margin(states) for m in self.members], dim=-1).amin(-1)

    def sample(self, n, generator=None, fill: torch.Tensor | None = None):
        """Sample ``n`` full states; coordinates no member constrains come from ``fill`` (else 0)."""
        n = check_positive_int("n", n, allow_zero=True)
        if fill is None:
            out = torch.zeros(n, self.state_dim, device=self._like.device, dtype=self._like.dtype)
        else:
            if fill.shape != (n, self.state_dim):
                raise ValueError(f"fill has shape {tuple(fill.shape)}, expected ({n}, {self.state_dim}).")
            out = fill.clone()
        for member in self.members:
            out[:, list(member.dims)] = member.sample(n, generator)
        return out

    def sampling_box(self):
        """Over the full state: the members' boxes on their coordinates, ``(-inf, inf)`` on free ones."""
        low = torch.full((self.state_dim,), -torch.inf, device=self._like.device, dtype=self._like.dtype)
        high = torch.full((self.state_dim,), torch.inf, device=self._like.device, dtype=self._like.dtype)
        for member in self.members:
            m_low, m_high = member.sampling_box()
            low[list(member.dims)], high[list(member.dims)] = m_low.to(low), m_high.to(high)
        return low, high

    def dilate(self, delta):
        """Each member dilated on its own coordinates: exact where every member's dilation is, since
        the box ``[-delta, delta]`` is itself a product over coordinates.

        Example:
            >>> su = Product([Ball([5.0, 0.0], 1.0, dims=(0, 1)), Box([-2.0], [5.0], dims=(2,))], state_dim=3)
            >>> big = su.dilate([0.0, 0.0, 0.5])
            >>> big.contains(torch.tensor([[5.0, 0.0, 5.4], [5.0, 0.0, 5.6]]))
            tensor([ True, False])
        """
        return Product([m.dilate(delta) for m in self.members], state_dim=self.state_dim)
