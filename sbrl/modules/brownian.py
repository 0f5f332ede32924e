"""A Brownian motion on a fixed time grid, built from pre-drawn standard normals.

``torchsde.sdeint`` draws its noise from a Brownian object. To make an imagined rollout
reproducible from a ``torch.Generator`` (and comparable, noise for noise, with a hand-written loop),
:class:`GridBrownian` answers ``bm(ta, tb)`` from increments drawn in advance on the solver's grid.
It supports the fixed-step solvers that need only increments (``"euler"``, ``"milstein"``); it has no
Lévy area, so ``"srk"`` is refused by ``torchsde`` itself.
"""

from __future__ import annotations

import torch
from torchsde import BaseBrownian


class GridBrownian(BaseBrownian):
    """Brownian motion on the grid ``t0 + k h`` (k = 0..K) from normals ``z`` of shape ``(K, batch, channels)``.

    ``W(t0 + k h) = sqrt(h) * sum_{i<k} z_i``; a query off the grid raises ``ValueError``.

    Example:
        >>> z = torch.ones(2, 1, 1)
        >>> bm = GridBrownian(z, t0=0.0, step=0.25)
        >>> bm(0.0, 0.5)
        tensor([[1.]])
    """

    __slots__ = ("_w", "_t0", "_h", "_steps")

    def __init__(self, z: torch.Tensor, t0: float, step: float):
        if z.ndim != 3:
            raise ValueError(f"GridBrownian needs normals of shape (steps, batch, channels), got {tuple(z.shape)}.")
        self._t0, self._h, self._steps = float(t0), float(step), z.shape[0]
        zero = torch.zeros_like(z[:1])
        self._w = torch.cat((zero, torch.cumsum(z, 0) * step**0.5), 0)

    def _index(self, t) -> int:
        k = (float(t) - self._t0) / self._h
        i = round(k)
        if abs(k - i) > 1e-3 or not 0 <= i <= self._steps:
            raise ValueError(
                f"GridBrownian was queried at t={float(t):.6g}, off its grid t0={self._t0} + k*{self._h} "
                f"(k = 0..{self._steps}); use a fixed-step solver ('euler' or 'milstein') with dt = {self._h}."
            )
        return i

    def __call__(self, ta, tb=None, return_U=False, return_A=False):
        if return_U or return_A:
            raise ValueError("GridBrownian has no space-time or Lévy area; use solver 'euler' or 'milstein'.")
        if tb is None:
            return self._w[self._index(ta)]
        return self._w[self._index(tb)] - self._w[self._index(ta)]

    def __repr__(self):
        return f"GridBrownian(t0={self._t0}, step={self._h}, steps={self._steps}, shape={tuple(self.shape)})"

    @property
    def dtype(self):
        return self._w.dtype

    @property
    def device(self):
        return self._w.device

    @property
    def shape(self):
        return self._w.shape[1:]

    @property
    def levy_area_approximation(self):
        return "none"
