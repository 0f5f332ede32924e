"""Pictures of trajectories with the unsafe set drawn (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from sbrl.envs.sets import Ball, Box, Product, StateSet  # noqa: E402

_FAR = 1e3


def draw_set(ax, state_set: StateSet, dims: tuple[int, int], **style) -> list[tuple[float, float, float, float]]:
    """Draw the parts of ``state_set`` that live on the plotted coordinates ``dims``.

    Returns the finite extent ``(x0, x1, y0, y1)`` of each drawn part (infinite sides clipped to the
    part's sampling range).

    Balls on exactly ``dims`` become circles, boxes on a subset of ``dims`` become rectangles
    (infinite or missing sides run off the plot). Members on other coordinates are not drawn: the
    picture is a projection.
    """
    members = list(state_set.members) if isinstance(state_set, Product) else [state_set]
    extents = []
    for member in members:
        if isinstance(member, Ball) and tuple(member.dims) == tuple(dims):
            (cx, cy), r = member.center.tolist(), member.radius
            ax.add_patch(Circle((cx, cy), r, **style))
            extents.append((cx - r, cx + r, cy - r, cy + r))
        elif isinstance(member, Box) and set(member.dims) <= set(dims):
            lo, hi = [-_FAR, -_FAR], [_FAR, _FAR]
            seen_lo, seen_hi = [None, None], [None, None]
            for k, d in enumerate(member.dims):
                axis = dims.index(d)
                lo[axis] = max(float(member.low[k]), -_FAR)
                hi[axis] = min(float(member.high[k]), _FAR)
                seen_lo[axis], seen_hi[axis] = float(member.sample_low[k]), float(member.sample_high[k])
            ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **style))
            if None not in seen_lo:
                extents.append((seen_lo[0], seen_hi[0], seen_lo[1], seen_hi[1]))
            else:
                axis = 0 if seen_lo[0] is not None else 1
                extents.append((seen_lo[0], seen_hi[0], None, None) if axis == 0 else (None, None, seen_lo[1], seen_hi[1]))
    return extents


def plot_trajectories(
    ax,
    states: torch.Tensor,
    unsafe: torch.Tensor,
    unsafe_set: StateSet,
    dims: tuple[int, int] = (0, 1),
    names: Sequence[str] = ("", ""),
    title: str = "",
    max_lines: int = 100,
) -> None:
    """Plot ``(batch, time, state_dim)`` trajectories on coordinates ``dims`` over the unsafe set.

    Trajectories that ever entered Su (``unsafe``: a ``(batch,)`` mask) are drawn in red.
    """
    states = states.detach().cpu()
    unsafe = unsafe.detach().cpu()
    extents = draw_set(ax, unsafe_set, dims, color="tab:red", alpha=0.25, lw=0, label="unsafe set")
    for i in range(min(max_lines, states.shape[0])):
        ax.plot(states[i, :, dims[0]], states[i, :, dims[1]], lw=0.6,
                color="tab:red" if bool(unsafe[i]) else "tab:blue", alpha=0.5)
    ax.plot(states[:, 0, dims[0]], states[:, 0, dims[1]], "k.", ms=2, label="start")
    xs = [float(states[..., dims[0]].min()), float(states[..., dims[0]].max())]
    ys = [float(states[..., dims[1]].min()), float(states[..., dims[1]].max())]
    for x0, x1, y0, y1 in extents:
        xs += [v for v in (x0, x1) if v is not None]
        ys += [v for v in (y0, y1) if v is not None]
    pad_x, pad_y = 0.05 * (max(xs) - min(xs)) + 0.1, 0.05 * (max(ys) - min(ys)) + 0.1
    ax.set_xlim(min(xs) - pad_x, max(xs) + pad_x)
    ax.set_ylim(min(ys) - pad_y, max(ys) + pad_y)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title, fontsize=9)


def save_figure(fig, path: str | Path) -> Path:
    """Save ``fig`` as a PNG at ``path`` (parents created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


@torch.no_grad()
def plot_barrier_levels(ax, barrier, spec, dims: tuple[int, int] = (0, 1), names: Sequence[str] = ("", ""), resolution: int = 200, title: str = "") -> None:
    """Filled level sets of ``barrier`` over the box of the 2-D state space, with S0 and Su drawn."""
    low, high = spec.state_box()
    axes = [torch.linspace(float(low[d]), float(high[d]), resolution) for d in dims]
    grid_x, grid_y = torch.meshgrid(*axes, indexing="xy")
    states = torch.zeros(resolution * resolution, spec.state_dim)
    states[:, dims[0]], states[:, dims[1]] = grid_x.reshape(-1), grid_y.reshape(-1)
    values = barrier.value(states.to(low.device)).reshape(resolution, resolution).cpu()
    levels = [0, 1e-3, 1e-2, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 0.95, 1.0001]
    filled = ax.contourf(grid_x, grid_y, values, levels=levels, cmap="viridis")
    ax.figure.colorbar(filled, ax=ax, label="B(s)")
    draw_set(ax, spec.unsafe_set, dims, fill=False, ec="tab:red", lw=1.5, label="unsafe set")
    draw_set(ax, spec.initial_set, dims, fill=False, ec="white", lw=1.5, label="initial set")
    # the drawn sets may run far off S (a half-space is clipped at +-1e3): the picture is S's box
    ax.set_xlim(float(low[dims[0]]), float(high[dims[0]]))
    ax.set_ylim(float(low[dims[1]]), float(high[dims[1]]))
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title, fontsize=9)


def plot_series(ax, values: torch.Tensor, unsafe: torch.Tensor, ylabel: str, title: str = "", max_lines: int = 100) -> None:
    """``(batch, time)`` series (for example B along trajectories); those of unsafe runs in red."""
    values, unsafe = values.detach().cpu(), unsafe.detach().cpu()
    for i in range(min(max_lines, values.shape[0])):
        ax.plot(values[i], lw=0.6, alpha=0.5, color="tab:red" if bool(unsafe[i]) else "tab:blue")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)


def plot_curves(history: dict[str, list[float]], keys: Sequence[str], path: str | Path) -> Path | None:
    """One panel per logged value in ``keys`` (those present in ``history``; ``prefix*`` matches every key starting so) against its log index.

    A value whose standard error is logged beside it (``<key>_stderr``, as ``model/heldout_nll_stderr``)
    is drawn with a band of two standard errors either side, so that a rise can be read against its noise.
    """
    present = []
    for key in keys:
        matches = sorted(k for k in history if k.startswith(key[:-1])) if key.endswith("*") else [key]
        present += [k for k in matches if history.get(k) and k not in present]
    if not present:
        return None
    fig, axes = plt.subplots(1, len(present), figsize=(3.2 * len(present), 2.8), squeeze=False)
    for ax, key in zip(axes[0], present):
        x = range(1, len(history[key]) + 1)
        ax.plot(x, history[key], marker=".")
        stderr = history.get(f"{key}_stderr")
        if stderr is not None and len(stderr) == len(history[key]):
            mean, err = np.asarray(history[key], dtype=float), 2 * np.asarray(stderr, dtype=float)
            ax.fill_between(x, mean - err, mean + err, alpha=0.3, label="2 standard errors")
        ax.set_xlabel("logged iteration")
        ax.set_title(key, fontsize=9)
    return save_figure(fig, path)
