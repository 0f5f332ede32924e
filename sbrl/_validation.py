"""Input checks shared by every public entry point.

Each helper raises an error whose message names the offending value, says what was expected and
how to fix it, so that a wrong call fails at once and not an hour into training.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raise ``ValueError`` if ``tensor`` holds a NaN or an infinity.

    Example:
        >>> check_finite("state", torch.zeros(3))
        >>> check_finite("state", torch.tensor([0.0, float("nan")]))
        Traceback (most recent call last):
        ...
        ValueError: state holds 1 non-finite value(s) (NaN or inf) ...
    """
    bad = ~torch.isfinite(tensor)
    if bool(bad.any()):
        raise ValueError(
            f"{name} holds {int(bad.sum())} non-finite value(s) (NaN or inf) out of "
            f"{tensor.numel()}; expected finite numbers. Check the policy output or the data "
            f"that produced it (first bad index: {tuple(bad.nonzero()[0].tolist())})."
        )


def check_last_dim(name: str, tensor: torch.Tensor, size: int) -> None:
    """Raise ``ValueError`` unless ``tensor`` has at least one dim and its last dim is ``size``.

    Example:
        >>> check_last_dim("action", torch.zeros(5, 2), 2)
        >>> check_last_dim("action", torch.zeros(5, 3), 2)
        Traceback (most recent call last):
        ...
        ValueError: action has shape (5, 3) but its last dimension must be 2 ...
    """
    if tensor.ndim == 0 or tensor.shape[-1] != size:
        raise ValueError(
            f"{name} has shape {tuple(tensor.shape)} but its last dimension must be {size} "
            f"(shape (*batch, {size})). Reshape it or check which system it was built for."
        )


def check_positive_int(name: str, value, allow_zero: bool = False) -> int:
    """Return ``value`` as an int, raising ``ValueError`` if it is not a (strictly) positive integer."""
    ok = isinstance(value, (int,)) and not isinstance(value, bool)
    if ok:
        ok = value >= 0 if allow_zero else value > 0
    if not ok:
        bound = ">= 0" if allow_zero else ">= 1"
        raise ValueError(f"{name}={value!r} is invalid: expected an integer {bound}.")
    return int(value)


def check_positive_float(name: str, value) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is a finite number > 0."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is invalid: expected a positive number.") from None
    if not (out > 0 and out < float("inf")):
        raise ValueError(f"{name}={value!r} is invalid: expected a finite number > 0.")
    return out


def normalize_batch_size(batch_size) -> torch.Size:
    """Turn ``None``, an int or a sequence of ints into a ``torch.Size``; reject negatives.

    Example:
        >>> normalize_batch_size(4)
        torch.Size([4])
        >>> normalize_batch_size(None)
        torch.Size([])
        >>> normalize_batch_size(-1)
        Traceback (most recent call last):
        ...
        ValueError: batch_size=-1 is invalid: expected None, a non-negative int or a sequence of them, ...
    """
    if batch_size is None:
        return torch.Size([])
    dims = [batch_size] if isinstance(batch_size, int) else batch_size
    if isinstance(dims, Iterable):
        dims = list(dims)
        if all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims):
            return torch.Size(dims)
    raise ValueError(
        f"batch_size={batch_size!r} is invalid: expected None, a non-negative int or a sequence "
        "of them, e.g. batch_size=1024 or batch_size=(8, 128)."
    )


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (no repr quoting)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
