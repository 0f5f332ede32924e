"""Per-coordinate affine normalisation fitted from data, kept in buffers (so checkpoints carry it)."""

from __future__ import annotations

import torch
from torch import nn

from sbrl._validation import check_finite, check_last_dim, check_positive_int


class Normalizer(nn.Module):
    """``normalize(x) = (x - mean) / scale`` per coordinate; ``fit`` sets mean and scale from data.

    Until fitted it is the identity. Coordinates with (near-)zero spread get ``scale = min_scale``
    so that constant coordinates (a quaternion held at identity, say) do not blow up.

    Args:
        size (int): number of coordinates.
        min_scale (float): the smallest scale ``fit`` may set. Default ``1e-3``.

    Example:
        >>> norm = Normalizer(2)
        >>> norm.fit(torch.tensor([[0.0, 10.0], [2.0, 10.0], [1.0, 10.0]]))
        >>> norm.normalize(torch.tensor([[1.0, 10.0]]))
        tensor([[0., 0.]])
        >>> norm.scale
        tensor([1.0000, 0.0010])
    """

    def __init__(self, size: int, min_scale: float = 1e-3):
        super().__init__()
        self.size = check_positive_int("size", size)
        self.min_scale = float(min_scale)
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("scale", torch.ones(size))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        """Set mean and scale (std, floored at ``min_scale``) from ``data`` of shape ``(..., size)``."""
        check_last_dim("normalizer data", data, self.size)
        check_finite("normalizer data", data)
        flat = data.reshape(-1, self.size).to(self.mean)
        if flat.shape[0] < 2:
            raise ValueError(f"Normalizer.fit needs at least 2 rows of data, got {flat.shape[0]}.")
        self.mean.copy_(flat.mean(0))
        self.scale.copy_(flat.std(0).clamp_min(self.min_scale))

    @torch.no_grad()
    def fit_box(self, low, high) -> None:
        """Set mean and scale from a known box: its centre and half-width (the box maps onto [-1, 1]).

        Example:
            >>> norm = Normalizer(2)
            >>> norm.fit_box([-3.0, 0.0], [3.0, 10.0])
            >>> norm.normalize(torch.tensor([[3.0, 0.0]]))
            tensor([[ 1., -1.]])
        """
        low = torch.as_tensor(low, dtype=self.mean.dtype, device=self.mean.device).reshape(-1)
        high = torch.as_tensor(high, dtype=self.mean.dtype, device=self.mean.device).reshape(-1)
        if low.numel() != self.size or high.numel() != self.size or not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(f"fit_box needs {self.size} finite bounds per side, got low={low.tolist()}, high={high.tolist()}.")
        if not bool((high > low).all()):
            raise ValueError(f"fit_box needs low < high, got low={low.tolist()}, high={high.tolist()}.")
        self.mean.copy_((low + high) / 2)
        self.scale.copy_(((high - low) / 2).clamp_min(self.min_scale))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.scale

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.mean

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)
