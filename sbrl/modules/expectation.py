"""E[h(s') | s] under the model's Gaussian step: the conditional expectation of the supermartingale condition.

One Euler–Maruyama step of the model is ``s' ~ N(mean, diag(std^2))``. :class:`GaussianExpectation`
integrates a function (the barrier) against that Gaussian in one batched call, shared by the barrier
loss, the policy loss and the evaluator.

* ``rule="quadrature"`` (default): a deterministic rule over the *noisy* coordinates: a
  tensor-product Gauss–Hermite rule while ``nodes ** k`` stays within ``max_points`` (k noisy
  coordinates; 20 nodes in one dimension, 8 per axis in two, 4 in three), else the symmetric
  sigma-point rule (``2k + 1`` points, exact for polynomials of degree 3), which stays cheap where
  the noise enters many coordinates. Its standard error is zero: it has no sampling noise (a
  quadrature error remains, small for a smooth barrier).
* ``rule="monte_carlo"``: the mean of ``samples`` draws (default 8), with the standard error of
  that mean. Measured on a closed-form case, the sampling noise makes a tight barrier look violated
  (a martingale's sampled increase is positive half the time), which is why quadrature is the
  default.

Coordinates whose std (its largest value over the batch) is below ``rel_threshold`` times the
largest std are treated as deterministic (held at the mean): a learned model's floor-level
diffusion on noise-free coordinates would otherwise multiply the number of nodes for nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from sbrl._validation import check_positive_int

RULES = ("quadrature", "monte_carlo")


def gauss_hermite(nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes and weights (summing to 1) of the ``nodes``-point Gauss–Hermite rule for ``N(0, 1)``.

    Example:
        >>> x, w = gauss_hermite(5)
        >>> round(float((w * x**2).sum()), 6), round(float((w * x**4).sum()), 6)
        (1.0, 3.0)
    """
    x, w = np.polynomial.hermite_e.hermegauss(check_positive_int("nodes", nodes))
    return torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(w / w.sum(), dtype=torch.float64)


def sigma_points(k: int, kappa: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``2k + 1`` symmetric sigma points of ``N(0, I_k)`` and their (positive) weights.

    Points ``0`` and ``+-sqrt(k + kappa) e_i``; weights ``kappa / (k + kappa)`` and
    ``1 / (2 (k + kappa))``. Exact for polynomials of degree 3.
    """
    scale = math.sqrt(k + kappa)
    eye = torch.eye(k, dtype=torch.float64) * scale
    points = torch.cat((torch.zeros(1, k, dtype=torch.float64), eye, -eye))
    weights = torch.cat((torch.tensor([kappa / (k + kappa)], dtype=torch.float64), torch.full((2 * k,), 0.5 / (k + kappa), dtype=torch.float64)))
    return points, weights


class GaussianExpectation(nn.Module):
    """``E[fn(s')]`` for ``s' ~ N(mean, diag(std^2))``, batched, with the estimator's standard error.

    Args:
        rule (str): ``"quadrature"`` (default) or ``"monte_carlo"``.
        samples (int): draws of the Monte Carlo rule. Default 8.
        max_points (int): the most Gauss–Hermite points per state before the sigma-point rule takes
            over. Default 64.
        max_nodes (int): the most Gauss–Hermite nodes per axis. Default 20.
        rel_threshold (float): coordinates with std below this share of the largest are held at the
            mean. Default 0.05.
        kappa (float): the sigma-point rule's centre weight parameter. Default 1.
        generator (torch.Generator, optional): the Monte Carlo rule's source of normals.

    Example:
        >>> expect = GaussianExpectation()
        >>> mean, std = torch.zeros(3, 2), torch.tensor([[0.0, 1.0]] * 3)
        >>> value, stderr = expect(lambda s: s[..., 1:] ** 2, mean, std)   # E[Z^2] = 1
        >>> value.squeeze(-1), stderr.abs().max().item()
        (tensor([1., 1., 1.]), 0.0)
    """

    def __init__(
        self,
        rule: str = "quadrature",
        samples: int = 8,
        max_points: int = 64,
        max_nodes: int = 20,
        rel_threshold: float = 0.05,
        kappa: float = 1.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if rule not in RULES:
            raise ValueError(f"rule={rule!r} is not supported; choose one of {RULES}.")
        self.rule = rule
        self.samples = check_positive_int("samples", samples)
        self.max_points = check_positive_int("max_points", max_points)
        self.max_nodes = check_positive_int("max_nodes", max_nodes)
        if not 0 <= rel_threshold < 1:
            raise ValueError(f"rel_threshold={rel_threshold!r} must lie in [0, 1).")
        self.rel_threshold = float(rel_threshold)
        self.kappa = float(kappa)
        self.generator = generator
        self._rules: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def noisy_dims(self, std: torch.Tensor) -> list[int]:
        """The coordinates integrated over (see the module docstring)."""
        spread = std.detach().reshape(-1, std.shape[-1]).amax(0)
        top = float(spread.max()) if spread.numel() else 0.0
        if top <= 0:
            return []
        return [i for i, v in enumerate(spread.tolist()) if v > self.rel_threshold * top]

    def standard_rule(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(P, k)`` and weights ``(P,)`` of the deterministic rule for ``k`` noisy coordinates."""
        if k not in self._rules:
            nodes = min(self.max_nodes, int(math.floor(self.max_points ** (1.0 / k) + 1e-9)))
            if nodes >= 3:
                x, w = gauss_hermite(nodes)
                grids = torch.meshgrid(*([x] * k), indexing="ij")
                weights = torch.meshgrid(*([w] * k), indexing="ij")
                points = torch.stack([g.reshape(-1) for g in grids], -1)
                weight = torch.stack([g.reshape(-1) for g in weights], -1).prod(-1)
            else:
                points, weight = sigma_points(k, self.kappa)
            self._rules[k] = (points, weight)
        return self._rules[k]

    def rule_offsets(self, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The deterministic rule's standard-normal offsets over all coordinates ``(P, state_dim)`` (zero on the still ones) and weights ``(P,)``.

        The next states are ``mean + std * offsets[p]``; with no noisy coordinate, one zero offset of
        weight 1. (The Monte Carlo rule draws its own; this is the quadrature it falls back from.)

        Example:
            >>> offsets, weights = GaussianExpectation(max_points=3).rule_offsets(torch.tensor([[0.0, 1.0]]))
            >>> offsets[:, 0].abs().max().item(), round(weights.sum().item(), 6)
            (0.0, 1.0)
        """
        dims = self.noisy_dims(std)
        if not dims:
            return torch.zeros(1, std.shape[-1], device=std.device, dtype=std.dtype), torch.ones(1, device=std.device, dtype=std.dtype)
        points, weights = self.standard_rule(len(dims))
        offsets = torch.zeros(points.shape[0], std.shape[-1], device=std.device, dtype=std.dtype)
        offsets[:, dims] = points.to(std)
        return offsets, weights

    def forward(
        self, fn: Callable[[torch.Tensor], torch.Tensor], mean: torch.Tensor, std: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(E[fn(s')], stderr)``, each of shape ``fn``'s output for one state, ``(*batch, out)``.

        ``fn`` maps ``(*anything, state_dim)`` to ``(*anything, out)`` and is called once, on all
        nodes of all states.
        """
        if mean.shape != std.shape:
            raise ValueError(f"mean {tuple(mean.shape)} and std {tuple(std.shape)} must have the same shape.")
        dims = self.noisy_dims(std)
        if not dims:
            value = fn(mean)
            return value, torch.zeros_like(value)
        if self.rule == "monte_carlo":
            z = torch.zeros(self.samples, *mean.shape, device=mean.device, dtype=mean.dtype)
            z[..., dims] = torch.randn(
                self.samples, *mean.shape[:-1], len(dims), generator=self.generator, device=mean.device, dtype=mean.dtype
            )
            values = fn(mean + std * z)
            stderr = values.std(0) / math.sqrt(self.samples) if self.samples > 1 else torch.full_like(values[0], float("nan"))
            return values.mean(0), stderr
        offsets, weights = self.rule_offsets(std)
        shape = (offsets.shape[0],) + (1,) * (mean.ndim - 1) + (mean.shape[-1],)
        values = fn(mean + std * offsets.reshape(shape))
        w = weights.to(values).reshape((-1,) + (1,) * (values.ndim - 1))
        value = (w * values).sum(0)
        return value, torch.zeros_like(value)
