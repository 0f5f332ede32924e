"""What every training phase shares: named seed streams, the divergence guard and the one guarded step.

* :class:`SeedStream` and :func:`derived_seed`: every random stream of a run (network weights,
  real data, model noise, evaluations, ...) is seeded from the run's seed and a named stream id, and
  per outer iteration from ``(seed, iteration, stream)``, so a resumed run draws what the
  uninterrupted one drew.
* :class:`DivergenceGuard` and :class:`TrainingDivergedError`: a NaN or exploding loss stops
  training before the bad update is applied.
* :func:`guarded_step`: check, zero the gradients, backpropagate, clip (optionally), step; the one
  optimisation step of the model, barrier, policy and CMDP phases.
"""

from __future__ import annotations

import contextlib
import copy
import enum
import math
from collections.abc import Iterable, Iterator

import torch


class SeedStream(enum.IntEnum):
    """The random streams of a run; the value is the stream id passed to :func:`derived_seed`.

    Per iteration ``k`` (``derived_seed(seed, k, stream)``): ``ITERATION`` (torch's global RNG in
    the learning phases), ``MODEL_NOISE`` (the model env's generator: S0 samples, noise),
    ``BARRIER_SAMPLES`` (the barrier loss's S0 / Su samples), ``COLLECTION_ENV`` (the real env's
    seed for the batch), ``COLLECTION_TORCH`` (torch's global RNG while collecting: exploration
    noise), ``MINIBATCH_ORDER`` (a baseline's minibatch permutation), ``GUIDE`` (the guided phase's
    perturbations and batches).

    Per run (``derived_seed(seed, stream)``): ``EVALUATION`` (training-time evaluations),
    ``MODEL_ENV`` (the model env's initial generator), ``NETWORKS`` (initial weights),
    ``BARRIER_LOSS`` (the barrier loss's initial generator), ``BOUND`` (the final bound's
    retraining and samples), ``FINAL_REFIT`` (the model's final refit), ``MODEL_MISMATCH`` (the start
    states of the per-iteration Delta), ``HELDOUT_RUNS`` (the real runs of the data-only bound), ``IMAGINED_EVALUATION`` (the imagined
    evaluations of the ``imagined`` selection rule), ``FINAL_EVALUATION`` (the
    reported measurement's fresh evaluation seeds).
    """

    ITERATION = 0
    MODEL_NOISE = 1
    BARRIER_SAMPLES = 2
    COLLECTION_ENV = 3
    COLLECTION_TORCH = 4
    EVALUATION = 5
    MODEL_ENV = 6
    NETWORKS = 7
    BARRIER_LOSS = 8
    MINIBATCH_ORDER = 9
    BOUND = 11
    FINAL_REFIT = 12
    MODEL_MISMATCH = 13
    HELDOUT_RUNS = 14
    IMAGINED_EVALUATION = 15
    GUIDE = 16
    FINAL_EVALUATION = 10**6


def derived_seed(seed: int, *parts: int) -> int:
    """A seed for one piece of one iteration, a fixed function of the run's ``seed`` and ``parts``.

    Example:
        >>> derived_seed(0, SeedStream.COLLECTION_ENV) == derived_seed(0, 3) != derived_seed(0, SeedStream.COLLECTION_TORCH)
        True
        >>> derived_seed(0, 2, SeedStream.MODEL_NOISE) != derived_seed(0, 1, SeedStream.MODEL_NOISE)
        True
    """
    value = int(seed) & 0xFFFFFFFF
    for part in parts:
        value = (value * 1_000_003 + int(part) + 0x9E3779B9) % (2**61 - 1)
    return value


class TrainingDivergedError(RuntimeError):
    """A loss became NaN/inf or exploded; the caller keeps its last good checkpoint."""


class DivergenceGuard:
    """Raise :class:`TrainingDivergedError` when a loss is non-finite or above ``explode_factor`` times its first value (plus 1e3).

    Call :meth:`check` before the optimiser step, so that the bad update is never applied.

    Example:
        >>> guard = DivergenceGuard("model NLL", "lower the learning rate")
        >>> guard.check(1.5, step=0)
        >>> guard.check(float("nan"), step=1)
        Traceback (most recent call last):
        ...
        sbrl.trainers.common.TrainingDivergedError: model NLL diverged at step 1: nan (first value 1.5); lower the learning rate. ...
    """

    def __init__(self, what: str, hint: str, explode_factor: float = 1e3):
        self.what, self.hint, self.explode_factor = what, hint, float(explode_factor)
        self.first: float | None = None

    def check(self, value: float, step: int) -> None:
        self.first = value if self.first is None else self.first
        if not math.isfinite(value) or abs(value) > self.explode_factor * abs(self.first) + 1e3:
            raise TrainingDivergedError(
                f"{self.what} diverged at step {step}: {value!r} (first value {self.first:.4g}); {self.hint}. "
                "The parameters were not updated with this batch."
            )


def guarded_step(
    optimizer: torch.optim.Optimizer,
    loss: torch.Tensor,
    guard: DivergenceGuard,
    step: int,
    clip: tuple[Iterable[torch.Tensor], float] | None = None,
) -> float:
    """One optimisation step of ``loss`` (a scalar with a graph) after ``guard`` has accepted its value.

    The value is checked first (a diverged loss raises before anything moves); then the gradients
    are zeroed, ``loss`` is backpropagated, the gradient norm of ``clip = (parameters, max_norm)``
    is clipped when given, and ``optimizer`` steps. Returns the loss value.

    Example:
        >>> w = torch.nn.Parameter(torch.tensor([2.0]))
        >>> opt = torch.optim.SGD([w], lr=0.1)
        >>> guarded_step(opt, (w ** 2).sum(), DivergenceGuard("toy loss", "lower lr"), step=0), round(float(w.detach()), 2)
        (4.0, 1.6)
    """
    value = float(loss.detach())
    guard.check(value, step)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip is not None:
        parameters, max_norm = clip
        torch.nn.utils.clip_grad_norm_(parameters, max_norm)
    optimizer.step()
    return value


@contextlib.contextmanager
def weights_loaded(module: torch.nn.Module, state_dict: dict) -> Iterator[torch.nn.Module]:
    """Within the block ``module`` holds ``state_dict``; its own weights are put back after.

    Example:
        >>> net = torch.nn.Linear(1, 1)
        >>> own, zeros = net.weight.clone(), {k: torch.zeros_like(v) for k, v in net.state_dict().items()}
        >>> with weights_loaded(net, zeros):
        ...     float(net(torch.ones(1)))
        0.0
        >>> torch.equal(net.weight, own)
        True
    """
    own = copy.deepcopy(module.state_dict())
    module.load_state_dict(state_dict)
    try:
        yield module
    finally:
        module.load_state_dict(own)
