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


def check_bool(name: str, value) -> bool:
    """Return ``value`` if it is a ``bool``; raise ``TypeError`` for anything else (``0.1`` is no switch).

    Example:
        >>> check_bool("process_noise", False)
        False
        >>> check_bool("process_noise", 0.1)
        Traceback (most recent call last):
        ...
        TypeError: process_noise=0.1 is invalid: expected True or False (a switch), got a float. ...
    """
    if not isinstance(value, bool):
        raise TypeError(
            f"{name}={value!r} is invalid: expected True or False (a switch), got a "
            f"{type(value).__name__}. A noise level or coefficient goes to the system's own parameter."
        )
    return value


def check_positive_float(name: str, value) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is a finite number > 0."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is invalid: expected a positive number.") from None
    if not (out > 0 and out < float("inf")):
        raise ValueError(f"{name}={value!r} is invalid: expected a finite number > 0.")
    return out


def check_weight(name: str, value) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is finite and ``>= 0``."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is invalid: expected a number >= 0.") from None
    if not (0 <= out < float("inf")):
        raise ValueError(f"{name}={value!r} is invalid: expected a finite number >= 0 (a loss weight).")
    return out


def check_fraction(name: str, value, low_open: bool = True) -> float:
    """Return ``value`` as a float in ``(0, 1]`` (``[0, 1]`` with ``low_open=False``)."""
    out = check_weight(name, value)
    if out > 1 or (low_open and out == 0):
        raise ValueError(f"{name}={value!r} is invalid: expected a number in {'(0' if low_open else '[0'}, 1].")
    return out


def normalize_batch_size(batch_size) -> torch.Size:
    """Turn ``None``, an int or a sequence of ints into a ``torch.Size``; reject negatives and zeros.

    An empty batch (a zero dimension) is rejected up front: it has nothing to simulate, and TorchRL's
    samplers and rollouts are not written for it.

    Example:
        >>> normalize_batch_size(4)
        torch.Size([4])
        >>> normalize_batch_size(None)
        torch.Size([])
        >>> normalize_batch_size(0)
        Traceback (most recent call last):
        ...
        ValueError: batch_size=0 is invalid: expected None, a positive int or a sequence of them, ...
    """
    if batch_size is None:
        return torch.Size([])
    dims = [batch_size] if isinstance(batch_size, int) else batch_size
    if isinstance(dims, Iterable):
        dims = list(dims)
        if all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in dims):
            return torch.Size(dims)
    raise ValueError(
        f"batch_size={batch_size!r} is invalid: expected None, a positive int or a sequence "
        "of them, e.g. batch_size=1024 or batch_size=(8, 128); an empty batch (a zero dimension) "
        "has nothing to simulate."
    )


def as_real_tensor(name: str, value: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Cast an integer or floating ``value`` to ``dtype``; raise ``TypeError`` for bool or complex.

    Integer actions (``torch.tensor([[1]])``) are cast, as Gymnasium's ``np.asarray(a, float32)``
    does; a bool or complex tensor is almost certainly a bug and is rejected.

    Example:
        >>> as_real_tensor("action", torch.tensor([[2]]))
        tensor([[2.]])
        >>> as_real_tensor("action", torch.tensor([[True]]))
        Traceback (most recent call last):
        ...
        TypeError: action has dtype torch.bool; expected a real number type (float or integer, cast to torch.float32). ...
    """
    if value.dtype == torch.bool or value.is_complex():
        raise TypeError(
            f"{name} has dtype {value.dtype}; expected a real number type (float or integer, cast to "
            f"{dtype}). Convert it with .float() if the values are meant as numbers."
        )
    return value if value.dtype == dtype else value.to(dtype)


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (no repr quoting)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
