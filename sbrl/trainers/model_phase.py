"""The model phase: collect real transitions and fit the neural SDE on them from a TorchRL replay buffer."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from sbrl._validation import check_positive_int
from sbrl.objectives.sde_model_loss import SDEModelLoss
from sbrl.trainers.common import DivergenceGuard, guarded_step


def collect_transitions(env: EnvBase, frames: int, policy=None) -> TensorDictBase:
    """``frames`` real transitions of ``policy`` (``None``: uniformly random actions) through a TorchRL ``Collector``.

    Returns them flattened to one batch dimension, ready for ``ReplayBuffer.extend``.

    Example:
        >>> from sbrl.envs import make
        >>> data = collect_transitions(make("sde2d", batch_size=4, seed=0), frames=40)
        >>> data.shape, data["next", "observation"].shape
        (torch.Size([40]), torch.Size([40, 2]))
    """
    frames = check_positive_int("frames", frames)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    return data.reshape(-1)


@dataclass
class FitResult:
    """What :func:`fit_model` measured: the loss per step and the last diagnostics."""

    nll: list[float] = field(default_factory=list)
    mse: float = float("nan")
    pred_std: float = float("nan")


def fit_model(
    loss: SDEModelLoss,
    buffer: ReplayBuffer,
    steps: int,
    batch_size: int = 256,
    optimizer: torch.optim.Optimizer | None = None,
    lr: float = 1e-3,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    refit_normalization: bool | None = None,
    explode_factor: float = 1e3,
    progress: bool = False,
) -> FitResult:
    """Take ``steps`` gradient steps of ``loss`` (an :class:`SDEModelLoss`) on batches from ``buffer``.

    Only the model's parameters move (``loss.sde``); pass the trainer's ``optimizer`` to keep its
    state across calls, or let this create an Adam with ``lr``. The model's normalisations are
    fitted on everything in the buffer first when ``refit_normalization`` is ``True``, or, by default
    (``None``), only if they were never fitted (``sde.normalization_fitted``): refitting later moves
    the function the trained weights compute.

    Raises :class:`~sbrl.trainers.common.TrainingDivergedError` if the loss becomes non-finite or grows above
    ``explode_factor`` times its first value in magnitude (plus 1e3), before the optimiser step that
    would have stored the bad update.

    Args:
        loss: the likelihood loss wrapping the model.
        buffer: a TorchRL replay buffer of real transitions (keys as set on ``loss``).
        steps: gradient steps.
        batch_size: transitions per step.
        optimizer: optimiser over ``loss.sde.parameters()``; default Adam(lr).
        lr: learning rate of the default optimiser.
        scheduler: a learning-rate scheduler of ``optimizer``, stepped after every step.
        refit_normalization: fit the normalisations on the buffer's content first (see above).
        explode_factor: divergence threshold (see above).
        progress: show a tqdm bar.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> from sbrl.modules import NeuralSDE
        >>> s = torch.randn(512, 1)
        >>> a = torch.randn(512, 1)
        >>> data = TensorDict({"observation": s, "action": a, ("next", "observation"): s + 0.1 * a}, [512])
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(1000)); _ = rb.extend(data)
        >>> result = fit_model(SDEModelLoss(NeuralSDE(1, 1, hidden=16, depth=1), dt=0.1), rb, steps=50)
        >>> result.nll[-1] < result.nll[0]
        True
    """
    steps = check_positive_int("steps", steps)
    batch_size = check_positive_int("batch_size", batch_size)
    if len(buffer) == 0:
        raise ValueError("the replay buffer is empty; collect real transitions before fitting the model.")
    sde = loss.sde
    if refit_normalization or (refit_normalization is None and not bool(sde.normalization_fitted)):
        everything: TensorDictBase = buffer[:]
        sde.fit_normalization(
            loss.get_input(everything, "observation"), loss.get_input(everything, "action"),
            loss.get_input(everything, "next_observation"), loss.dt,
        )
    if optimizer is None:
        optimizer = torch.optim.Adam(sde.parameters(), lr=lr)
    result = FitResult()
    guard = DivergenceGuard("model NLL", "lower the learning rate or check the data for outliers", explode_factor)
    # at most one redraw a second, postfix included: piped to a file (a Hydra log, a Slurm job) the
    # bar stays readable instead of writing a postfix update per step
    bar = tqdm(range(steps), desc="model", disable=not progress, leave=False, mininterval=1.0)
    for step in bar:
        out = loss(buffer.sample(batch_size))
        value = out["loss_model_nll"]
        v = guarded_step(optimizer, value, guard, step)
        if scheduler is not None:
            scheduler.step()
        result.nll.append(v)
        if progress:
            bar.set_postfix(nll=f"{v:.3f}", refresh=False)
    result.mse, result.pred_std = float(out["model_mse"]), float(out["model_pred_std"])
    return result
