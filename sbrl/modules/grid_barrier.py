"""A barrier on a grid of a 2-D state space, synthesised by value iteration of the model's step under a fixed policy."""

from __future__ import annotations

import time
import warnings
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sbrl._validation import check_finite, check_last_dim, check_positive_float, check_positive_int
from sbrl.modules.expectation import GaussianExpectation

if TYPE_CHECKING:  # a type hint only
    from sbrl.envs.safety_spec import SafetySpec


def _stencil(per_side: tuple[int, int]) -> torch.Tensor:
    """Integer offsets ``(a, b)``, ``0 <= a < m1``, ``0 <= b < m2``, of a cell's stencil points on the lattice that splits each cell into ``(m1 - 1) x (m2 - 1)``, the four corners first (00, 10, 01, 11)."""
    m1, m2 = per_side
    a, b = torch.meshgrid(torch.arange(m1), torch.arange(m2), indexing="ij")
    ab = torch.stack((a.reshape(-1), b.reshape(-1)), -1)
    corner = ((ab[:, 0] == 0) | (ab[:, 0] == m1 - 1)) & ((ab[:, 1] == 0) | (ab[:, 1] == m2 - 1))
    order = (ab[corner][:, 0] > 0).long() + 2 * (ab[corner][:, 1] > 0).long()  # 00, 10, 01, 11
    return torch.cat((ab[corner][order.argsort()], ab[~corner]))


def _subdivide(axis: torch.Tensor, parts: int) -> torch.Tensor:
    """The axis with each interval split into ``parts`` equal pieces."""
    if parts == 1:
        return axis
    frac = torch.arange(parts, dtype=axis.dtype) / parts
    inner = (axis[:-1, None] + axis.diff()[:, None] * frac).reshape(-1)
    return torch.cat((inner, axis[-1:]))


def _bilinear_weights(tu: torch.Tensor) -> torch.Tensor:
    """The weights of a cell's corners (00, 10, 01, 11) at local coordinates ``tu`` ``(..., 2)`` in [0, 1]^2, ``(..., 4)``."""
    t, u = tu[..., 0], tu[..., 1]
    return torch.stack(((1 - t) * (1 - u), t * (1 - u), (1 - t) * u, t * u), -1)


def grid_axis(low: float, high: float, spacing: float, marks=(), refine: tuple[float, float, float] | None = None) -> torch.Tensor:
    """Sorted grid coordinates from ``low`` to ``high`` at most ``spacing`` apart, with every mark in ``(low, high)`` a node.

    ``refine = (lo, hi, fine_spacing)`` uses the finer spacing on ``[lo, hi]``. Marks are where the
    value function may bend or jump (the faces of Su): a node on each keeps a cell from straddling one.

    Example:
        >>> grid_axis(-1.0, 1.0, 0.5, marks=[0.1]).tolist()
        [-1.0, -0.5, 0.0, 0.10000000149011612, 0.5, 1.0]
    """
    low, high, spacing = float(low), float(high), check_positive_float("spacing", spacing)
    if not low < high:
        raise ValueError(f"grid_axis needs low < high, got low={low}, high={high}.")
    pieces = [(low, high, spacing)]
    if refine is not None:
        lo, hi, fine = max(float(refine[0]), low), min(float(refine[1]), high), check_positive_float("refine spacing", refine[2])
        if not lo < hi:
            raise ValueError(f"refine={tuple(refine)} does not overlap [{low}, {high}]: give lo < hi inside the axis.")
        pieces = [(low, lo, spacing), (lo, hi, fine), (hi, high, spacing)]
    points = {float(m) for m in torch.as_tensor(list(marks), dtype=torch.float32).tolist() if low < float(m) < high}
    for a, b, h in pieces:
        n = max(1, int(torch.ceil(torch.tensor((b - a) / h - 1e-9)).item()))
        points.update(a + (b - a) * k / n for k in range(n + 1))
    axis = torch.tensor(sorted(points), dtype=torch.float32)  # the barrier's precision: a mark and a node that round alike merge
    keep = torch.cat([torch.tensor([True]), axis.diff() > 1e-6])
    return axis[keep]


class PinnedBilinear(nn.Module):
    """``B(s) = 1`` on the unsafe set, else the bilinear interpolant of ``values`` over the grid ``axes`` (the state clamped to the grid's box).

    Args:
        axes (tuple of two 1-D tensors): the increasing node coordinates of s1 and s2.
        values (tensor): ``(len(axes[0]), len(axes[1]))`` node values in [0, 1].
        unsafe_set (StateSet): where B is 1.
    """

    def __init__(self, axes, values: torch.Tensor, unsafe_set):
        super().__init__()
        if len(axes) != 2:
            raise ValueError(f"a grid barrier has two axes (a 2-D state space), got {len(axes)}.")
        x1, x2 = (torch.as_tensor(a, dtype=torch.float32).reshape(-1) for a in axes)
        for name, axis in (("axes[0]", x1), ("axes[1]", x2)):
            if axis.numel() < 2 or not bool((axis.diff() > 0).all()):
                raise ValueError(f"{name} must hold at least two strictly increasing coordinates, got {axis.tolist()[:8]}.")
        values = torch.as_tensor(values, dtype=torch.float32)
        if values.shape != (x1.numel(), x2.numel()):
            raise ValueError(f"values has shape {tuple(values.shape)}; expected {(x1.numel(), x2.numel())} (one per grid node).")
        check_finite("values", values)
        self.register_buffer("x1", x1)
        self.register_buffer("x2", x2)
        self.register_buffer("values", values)
        object.__setattr__(self, "unsafe_set", unsafe_set)  # the task's set, not a learned weight

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        check_last_dim("barrier input", state, 2)
        (i, t), (j, u) = _locate(self.x1, state[..., 0]), _locate(self.x2, state[..., 1])
        v = self.values
        w = _bilinear_weights(torch.stack((t, u), -1))
        inner = w[..., 0] * v[i, j] + w[..., 1] * v[i + 1, j] + w[..., 2] * v[i, j + 1] + w[..., 3] * v[i + 1, j + 1]
        inner = inner.to(state.dtype).clamp(0.0, 1.0)  # the weights' rounding can carry a value of 1 a hair above it
        return torch.where(self.unsafe_set.contains(state), torch.ones_like(inner), inner).unsqueeze(-1)


def _locate(axis: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cell index ``i`` with ``axis[i] <= q <= axis[i + 1]`` and the local coordinate in [0, 1] (``q`` clamped to the axis)."""
    q = q.to(axis.dtype).clamp(axis[0], axis[-1])
    i = (torch.searchsorted(axis, q.contiguous(), right=True) - 1).clamp(0, axis.numel() - 2)
    return i, (q - axis[i]) / (axis[i + 1] - axis[i])


class GridBarrier(TensorDictModule):
    """A barrier on a grid of a 2-D state space: ``observation`` -> ``barrier``, 1 on Su, bilinear between nodes elsewhere.

    Contract: the same interface as :class:`~sbrl.modules.SoftBarrier` (``value``, ``unsafe_set``),
    so the evaluator's bounds (:func:`~sbrl.evaluation.sampled_conditions`,
    :func:`~sbrl.certificates.grid_lower_bound`) read it unchanged. It is built by
    :meth:`from_value_iteration`, not trained by gradient: for a fixed policy and a model env on a
    2-D state space, the node values are the least fixed point (or the ``iterations``-th iterate)
    of an *upper* Bellman operator of the model's one-step Gaussian transition, so that B is a
    supermartingale outside Su at every point the grid reads, not only at the nodes.

    Why a grid: where the step moves a coordinate without noise (``sde2d``'s s1), the probability of
    reaching Su jumps across the states whose next step lands on a face of Su, and a continuous
    barrier (an MLP) pays the jump in ``c`` however it is trained. The grid's operator raises the
    corners of a cell the jump crosses to the largest next-step value in the cell, which keeps the
    supermartingale condition across it at the price of a slightly larger eta.

    Args:
        axes, values, unsafe_set: as :class:`PinnedBilinear`.
        in_key, out_key (NestedKey): TensorDict keys. Defaults ``"observation"`` and ``"barrier"``.

    Example:
        >>> from tensordict import TensorDict
        >>> from sbrl.envs import make
        >>> spec = make("sde2d").safety_spec
        >>> x = torch.linspace(-3, 3, 7)
        >>> barrier = GridBarrier((x, x), torch.zeros(7, 7), spec.unsafe_set)
        >>> barrier.value(torch.tensor([[-0.5, 1.5], [0.5, 0.5]])).squeeze(-1).tolist()
        [1.0, 0.0]
        >>> barrier(TensorDict({"observation": torch.zeros(3, 2)}, [3]))["barrier"].shape
        torch.Size([3, 1])
    """

    def __init__(self, axes, values: torch.Tensor, unsafe_set, in_key: NestedKey = "observation", out_key: NestedKey = "barrier"):
        super().__init__(PinnedBilinear(axes, values, unsafe_set), in_keys=[in_key], out_keys=[out_key])
        self.state_dim = 2
        self.synthesis: dict = {}

    @property
    def unsafe_set(self):
        return self.module.unsafe_set

    def value(self, state: torch.Tensor) -> torch.Tensor:
        """``B(state)`` of shape ``(*batch, 1)`` from a ``(*batch, 2)`` tensor."""
        return self.module(state)

    @classmethod
    def axes_for(cls, spec: "SafetySpec", spacing: float = 0.05, refine=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Axes over the box of the spec's S with a node on each face of Su's box; ``refine`` a ``((lo1, hi1), (lo2, hi2), fine_spacing)`` box of finer spacing (one number or one per axis).

        Example:
            >>> from sbrl.envs import make
            >>> x1, x2 = GridBarrier.axes_for(make("sde2d").safety_spec, spacing=0.5)
            >>> len(x1), len(x2), float(x2[0]), bool((x2 == 1.2).any())
            (13, 15, -3.0, True)
        """
        if spec.state_dim != 2:
            raise ValueError(f"a grid barrier covers 2-D state spaces only; this one has {spec.state_dim} dimensions.")
        low, high = spec.state_box()
        su_low, su_high = spec.set_box(spec.unsafe_set)
        axes = []
        for k in range(2):
            marks = [float(su_low[k]), float(su_high[k])] if k in spec.unsafe_set.dims else []
            fine = None
            if refine is not None:
                fine = (refine[k][0], refine[k][1], refine[2] if isinstance(refine[2], (int, float)) else refine[2][k])
            axes.append(grid_axis(float(low[k]), float(high[k]), spacing, marks, fine))
        return axes[0], axes[1]

    @classmethod
    @torch.no_grad()
    def from_value_iteration(
        cls, model_env, policy, axes=None, iterations: int | None = None, tolerance: float = 1e-7,
        expectation: GaussianExpectation | None = None, jump_samples: int = 9, stencil: tuple[int, int] = (5, 5),
        step_cost: float = 0.0, progress: bool = False,
    ) -> "GridBarrier":
        """The grid barrier of ``policy`` under ``model_env``'s step (:meth:`~sbrl.envs.SDEModelEnv.transition`), by an upper value iteration.

        With ``F(s) = E[B(s') | s]`` (the model's Gaussian step at the policy's action, by
        ``expectation``'s rule, the one the evaluator measures ``c`` with; next states in Su count
        1) and ``B`` the grid's current interpolant, each iteration sets every node to the largest
        of what its adjacent cells need:

        * a cell where F is smooth (every point of its ``stencil``, an ``m1 x m2`` lattice of the
          cell with its corners, sends its quadrature points into Su or out of it alike): ``F`` at
          the node plus the cell's interpolation shortfall ``max (F - bilinear of F's corner
          values)`` over the stencil, so that B >= F on the cell up to what the stencil misses. Where
          the step moves a coordinate without noise (``sde2d``'s s1), F carries B's kinks along
          the preimages of the node lines, inside the cells; on ``sde2d`` at spacing 0.005 the
          largest increase at imagined states was 4.4e-4 with 3 x 3, 1.1e-5 and 1.8e-4 with 5 x 3
          (two grids), 2.1e-5 and 3.7e-5 with the default 5 x 5;
        * a cell that a jump of F crosses (the stencil disagrees): the largest F over a
          ``jump_samples``-square of points of the cell, so that B >= F across the jump.

        Each node is then lowered by ``step_cost`` (B = max(0, need - step_cost): the smallest
        c-martingale for c = ``step_cost``), clipped to [0, 1], and never decreases. From B = 0 off
        Su the iterates increase to the operator's least fixed point; it stops when no node moves by
        more than ``tolerance`` or after ``iterations`` (default: the model's horizon). With
        ``step_cost = 0`` that fixed point is an upper bound of the probability of *ever* reaching
        Su, which tends to 1 for a closed loop that keeps coming back near Su (an undamped orbit);
        a small ``step_cost`` trades ``T step_cost`` of the c-martingale bound for convergence there.
        ``synthesis`` on the result records the iterations, the last largest move (``residual``:
        the iterate's own supermartingale defect is of this order), the cells and jump cells, the
        seconds and whether it converged.

        ``axes`` default to :meth:`axes_for` of the model's spec at spacing 0.05. Memory and time
        grow with the nodes times the stencil's lattice points ((m1 - 1)(m2 - 1) per node: 16 at
        5 x 5) times the rule's points times 4, 8 bytes each. Raises ``ValueError`` on
        a state space that is not 2-D or bad sizes.

        Example:
            >>> from sbrl.envs import KnownModelEnv, make
            >>> from sbrl.control import reference_controller
            >>> real = make("sde2d")
            >>> model = KnownModelEnv.from_env(real)
            >>> axes = GridBarrier.axes_for(real.safety_spec, spacing=0.25)
            >>> barrier = GridBarrier.from_value_iteration(model, reference_controller(real), axes, iterations=20)
            >>> barrier.synthesis["iterations"], float(barrier.value(torch.tensor([[-0.5, 1.0]]))) > float(barrier.value(torch.tensor([[2.0, -2.0]])))
            (20, True)
        """
        spec = model_env.safety_spec
        if spec.state_dim != 2:
            raise ValueError(f"a grid barrier covers 2-D state spaces only; this one has {spec.state_dim} dimensions.")
        iterations = int(model_env.horizon) if iterations is None else check_positive_int("iterations", iterations)
        jump_samples = check_positive_int("jump_samples", jump_samples)
        if jump_samples < 2:
            raise ValueError(f"jump_samples={jump_samples} is invalid: expected at least 2 points per side of a jump cell.")
        if not tolerance >= 0:
            raise ValueError(f"tolerance={tolerance!r} must be >= 0.")
        if not 0 <= step_cost < 1:
            raise ValueError(f"step_cost={step_cost!r} must lie in [0, 1): it is the increase of E[B] a step the barrier may keep.")
        expectation = expectation or GaussianExpectation()
        x1, x2 = cls.axes_for(spec) if axes is None else (torch.as_tensor(a, dtype=torch.float64).reshape(-1) for a in axes)
        barrier = cls((x1, x2), torch.zeros(len(x1), len(x2)), spec.unsafe_set)
        x1, x2 = barrier.module.x1.double(), barrier.module.x2.double()
        n1, n2, device = len(x1), len(x2), model_env.device
        start = time.perf_counter()

        # the cells outside Su (a cell is in or out as a whole where the axes carry Su's faces)
        ci, cj = torch.meshgrid(torch.arange(n1 - 1), torch.arange(n2 - 1), indexing="ij")
        ci, cj = ci.reshape(-1), cj.reshape(-1)
        width = torch.stack((x1.diff()[ci], x2.diff()[cj]), -1)
        origin = torch.stack((x1[ci], x2[cj]), -1)
        outside = ~spec.is_unsafe((origin + 0.5 * width).float())
        ci, cj, width, origin = ci[outside], cj[outside], width[outside], origin[outside]
        corner_nodes = torch.stack(((ci * n2 + cj), (ci + 1) * n2 + cj, ci * n2 + cj + 1, (ci + 1) * n2 + cj + 1), -1)
        # every cell's stencil lies on one lattice (neighbours share their edge points): F is read once per lattice point
        m1, m2 = (check_positive_int("stencil", m) for m in stencil)
        if m1 < 2 or m2 < 2:
            raise ValueError(f"stencil={tuple(stencil)} is invalid: expected at least 2 points per side (the corners).")
        ab = _stencil((m1, m2))
        tu = ab.double() / torch.tensor([m1 - 1, m2 - 1], dtype=torch.float64)
        k = len(ab)
        lx1, lx2 = _subdivide(x1, m1 - 1), _subdivide(x2, m2 - 1)
        lattice = torch.stack(torch.meshgrid(lx1, lx2, indexing="ij"), -1).reshape(-1, 2)
        stencil_index = (ci[:, None] * (m1 - 1) + ab[:, 0]) * len(lx2) + cj[:, None] * (m2 - 1) + ab[:, 1]  # (cells, k)
        reader = _NextStepReader(model_env, policy, expectation, x1, x2, spec)
        lattice_read = reader.compile(lattice)
        pattern = lattice_read.pattern[stencil_index]  # (cells, k, Q)
        jump = ~(pattern == pattern[:, :1]).all(-1).all(-1)
        del pattern
        fine = torch.linspace(0, 1, jump_samples, dtype=torch.float64)
        fine_tu = torch.stack(torch.meshgrid(fine, fine, indexing="ij"), -1).reshape(-1, 2)
        jump_points = origin[jump].unsqueeze(1) + width[jump].unsqueeze(1) * fine_tu
        jump_read = reader.compile(jump_points.reshape(-1, 2)) if jump.any() else None
        interp = _bilinear_weights(tu).to(torch.float32)  # (k, 4)
        smooth_corners, jump_corners = corner_nodes[~jump].reshape(-1), corner_nodes[jump].reshape(-1)

        values = torch.zeros(n1 * n2)
        residual, done = float("nan"), 0
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=iterations, desc="value iteration")
        for done in range(1, iterations + 1):
            f = lattice_read(values)[stencil_index]
            shortfall = (f - f[:, :4] @ interp.T).amax(1).clamp_min(0.0)
            need = torch.zeros(n1 * n2)
            need.scatter_reduce_(0, smooth_corners, (f[~jump, :4] + shortfall[~jump, None]).reshape(-1), "amax")
            if jump.any():
                top = jump_read(values).reshape(int(jump.sum()), -1).amax(1).maximum(f[jump].amax(1))
                need.scatter_reduce_(0, jump_corners, top.repeat_interleave(4), "amax")
            new = torch.maximum(values, (need - step_cost).clamp(0.0, 1.0))
            residual = float((new - values).max())
            values = new
            if bar is not None:
                bar.update(1)
            if residual <= tolerance:
                break
        if bar is not None:
            bar.close()
        barrier.module.values.copy_(values.reshape(n1, n2))
        barrier.synthesis = {
            "iterations": done, "residual": residual, "nodes": n1 * n2, "cells": int(len(ci)), "jump_cells": int(jump.sum()),
            "seconds": time.perf_counter() - start, "converged": residual <= tolerance,
        }
        return barrier.to(device)


class _NextStepReader:
    """``F(p) = E[B(s') | p]`` at fixed points ``p`` as one sparse matrix over the grid's node values (plus the mass that lands in Su)."""

    def __init__(self, model_env, policy, expectation, x1, x2, spec):
        self.model_env, self.policy, self.expectation, self.x1, self.x2, self.spec = model_env, policy, expectation, x1, x2, spec

    def compile(self, points: torch.Tensor, chunk: int = 65536) -> "_CompiledRead":
        n2, n = len(self.x2), len(points)
        cols = vals = into_su = patterns = None
        width = 0
        for start, part in zip(range(0, n, chunk), points.split(chunk)):
            state = part.to(self.model_env.device, torch.float32)
            action = self.policy(TensorDict({"observation": state}, batch_size=state.shape[:-1])).get("action")
            mean, std = self.model_env.transition(state, action)
            mean, std = mean.cpu().double(), std.cpu().double()
            offsets, w = self.expectation.rule_offsets(std)
            w = w.double()
            q = mean.unsqueeze(1) + std.unsqueeze(1) * offsets  # (n, Q, 2)
            unsafe = self.spec.is_unsafe(q.float())
            (i, t), (j, u) = _locate(self.x1, q[..., 0]), _locate(self.x2, q[..., 1])
            corner = _bilinear_weights(torch.stack((t, u), -1)) * (w * ~unsafe).unsqueeze(-1)  # (n, Q, 4)
            node = torch.stack((i * n2 + j, (i + 1) * n2 + j, i * n2 + j + 1, (i + 1) * n2 + j + 1), -1)
            if cols is None:  # the rule's size fixes the entries per row (Q points x 4 corners): allocated once, filled in place
                width = node[0].numel()
                cols, vals = torch.empty(n * width, dtype=torch.int32), torch.empty(n * width, dtype=torch.float32)
                into_su, patterns = torch.empty(n, dtype=torch.float32), torch.empty(n, unsafe.shape[-1], dtype=torch.bool)
            elif node[0].numel() != width:
                raise ValueError("the expectation's rule changed its number of points between chunks; give it a fixed rule.")
            rows = slice(start * width, (start + len(part)) * width)
            cols[rows], vals[rows] = node.reshape(-1).to(torch.int32), corner.reshape(-1).float()
            into_su[start:start + len(part)] = (unsafe.double() * w).sum(1).float()
            patterns[start:start + len(part)] = unsafe
        # CSR built directly (no COO of everything), 32-bit indices where they fit: 8 bytes an entry
        entries = n * width
        index = torch.int32 if entries < 2**31 - 1 else torch.int64
        crow = torch.arange(0, entries + 1, max(width, 1), dtype=index)
        with warnings.catch_warnings():  # torch's notice that sparse CSR is a beta feature
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")
            matrix = torch.sparse_csr_tensor(crow, cols.to(index), vals, (n, len(self.x1) * n2), check_invariants=False)
        return _CompiledRead(matrix, into_su, patterns)


class _CompiledRead:
    def __init__(self, matrix, into_su, pattern):
        self.matrix, self.into_su, self.pattern = matrix, into_su, pattern

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        return self.matrix @ values + self.into_su
