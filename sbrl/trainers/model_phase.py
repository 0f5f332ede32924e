"""The model phase: collect real transitions and fit the neural SDE on them from a TorchRL replay buffer."""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm.auto import tqdm

from sbrl._validation import check_positive_int
from sbrl.objectives.sde_model_loss import SDEModelLoss
from sbrl.trainers.common import DivergenceGuard, guarded_step, weights_loaded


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


def model_region(spec, margin: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The box ``(low, high)`` the model is fitted and evaluated in: S's box enlarged by ``margin`` half-widths on every side.

    ``margin=0`` is S's box itself; the default 1 doubles it about its centre, so that a competent
    policy that briefly leaves S (a quadrotor faster than S's velocity bound) keeps its data, while
    a cart driven hundreds of metres away does not.

    Example:
        >>> from sbrl.envs import make_system
        >>> model_region(make_system("cartpole").safety_spec)[1]
        tensor([ 6.0000,  6.2832, 10.0000, 10.0000])
    """
    if not margin >= 0:
        raise ValueError(f"margin={margin!r} is invalid: expected a number >= 0 (half-widths of S's box).")
    low, high = spec.state_box()
    half = (high - low) / 2
    return low - margin * half, high + margin * half


def inside_mask(data: TensorDictBase, loss: SDEModelLoss, state_space) -> torch.Tensor:
    """The mask (``data``'s shape) of the transitions whose state and next state both lie in ``state_space``."""
    return state_space.contains(loss.get_input(data, "observation")) & state_space.contains(loss.get_input(data, "next_observation"))


def transitions_inside(data: TensorDictBase, loss: SDEModelLoss, state_space) -> TensorDictBase:
    """The transitions of ``data`` (flat) whose state and next state both lie in ``state_space``.

    Raises ``ValueError`` when none does (the real data never visited S: check the env or the sets).

    Example:
        >>> from tensordict import TensorDict
        >>> from sbrl.envs import Box
        >>> from sbrl.modules import NeuralSDE
        >>> s = torch.tensor([[0.0], [0.5], [2.0]])
        >>> data = TensorDict({"observation": s, "action": torch.zeros(3, 1), ("next", "observation"): s + 0.6}, [3])
        >>> transitions_inside(data, SDEModelLoss(NeuralSDE(1, 1), dt=0.1), Box([-1.0], [1.0]))["observation"]
        tensor([[0.]])
    """
    return _kept_inside(data, loss, state_space)[0]


def _kept_inside(data: TensorDictBase, loss: SDEModelLoss, state_space) -> tuple[TensorDictBase, torch.Tensor]:
    """:func:`transitions_inside` and the mask it kept them by."""
    inside = inside_mask(data, loss, state_space)
    if not bool(inside.any()):
        raise ValueError(
            f"none of the {data.shape[0]} real transitions stays inside the state space S; the model has nothing "
            "to fit. Check the system's sets, or fit on all transitions (state_space=None)."
        )
    return data[inside], inside


@torch.no_grad()
def _heldout_score(loss: SDEModelLoss, heldout: TensorDictBase, weights: dict | None = None) -> float:
    """The mean NLL of ``heldout`` under the model, or with ``weights`` loaded (its own are put back after)."""
    with contextlib.nullcontext() if weights is None else weights_loaded(loss.sde, weights):
        return float(loss.nll(heldout).mean())


@dataclass
class FitResult:
    """What :func:`fit_model` measured: the loss per step and the last diagnostics."""

    nll: list[float] = field(default_factory=list)
    mse: float = float("nan")
    pred_std: float = float("nan")
    heldout_nll: list[float] = field(default_factory=list)   # every ``eval_every`` steps, with a held-out split
    stopped_at: int | None = None                            # the step early stopping ended the fit at (its best weights kept)


def fit_model(
    loss: SDEModelLoss,
    buffer: ReplayBuffer,
    steps: int,
    batch_size: int = 256,
    optimizer: torch.optim.Optimizer | None = None,
    lr: float = 1e-3,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    refit_normalization: bool | None = None,
    refit_state_input: bool = False,
    explode_factor: float = 1e3,
    progress: bool = False,
    state_space=None,
    state_box=None,
    action_box=None,
    clamp_box=None,
    heldout_share: float = 0.0,
    patience: int = 4,
    eval_every: int = 25,
    recent: int = 0,
    recent_share: float = 0.0,
    average_decay: float = 0.0,
    linear_least_squares: bool = False,
) -> FitResult:
    """Take ``steps`` gradient steps of ``loss`` (an :class:`SDEModelLoss`) on batches from ``buffer``.

    Only the model's parameters move (``loss.sde``); pass the trainer's ``optimizer`` to keep its
    state across calls, or let this create an Adam with ``lr``. The model's normalisations are
    fitted on the training transitions first when ``refit_normalization`` is ``True``, or, by
    default (``None``), only if they were never fitted (``sde.normalization_fitted``): refitting
    later moves the function the trained weights compute. ``refit_state_input`` refits only the
    state input's normalisation of an already fitted model, on the training transitions and the
    held-out ones, and keeps the function
    (:meth:`~sbrl.modules.NeuralSDE.refit_state_normalization`). ``state_box`` and ``action_box``
    (``(low, high)``: the box of S, the action bounds) make the inputs' normalisations those known
    boxes instead of the data's, and ``clamp_box`` clamps the model's state input into a box (see
    :meth:`~sbrl.modules.NeuralSDE.fit_normalization`).

    The data rule: with ``state_space`` (a :class:`~sbrl.envs.StateSet`, the task's S), a
    transition whose state or next state lies outside S is dropped; the model is fitted on the rest
    only. Such transitions teach nothing about the region the task lives in, and on an unstable
    system (a cart driven hundreds of metres away) they dominate the loss and the normalisation.

    Early stopping: with ``heldout_share > 0`` every ``round(1 / heldout_share)``-th transition of
    the buffer (by position, so a transition held out once stays held out as the buffer grows) is
    kept out of training; every ``eval_every`` steps the model's NLL on them is measured, and after
    ``patience`` measurements without improvement the fit stops and the weights of the best one are
    restored.

    Recency: with ``recent_share > 0``, that share of every batch (rounded) is drawn from the
    newest ``recent`` transitions of the buffer (the batch the policy just collected: its last
    ``recent`` rows by storage position, so a buffer that has wrapped round is not supported; the
    loop's never does, its storage holds the whole run), after the rules above, and the rest from all of the training transitions: the model follows where the
    policy goes while it keeps fitting the older data.

    Averaging: with ``average_decay`` in (0, 1) the fit keeps an exponential moving average of the
    model's parameters (torch's :class:`~torch.optim.swa_utils.AveragedModel` with
    :func:`~torch.optim.swa_utils.get_ema_multi_avg_fn`, updated after every step) and ends by
    loading it into the model: the fitted weights are then the mean of the last
    ``~1 / (1 - average_decay)`` steps' instead of the last step's, which removes most of the
    minibatch noise of where one fit happens to stop (Polyak averaging). The optimiser's state is
    that of the raw iterates, so the next fit goes on from the average. With early stopping, the
    average is what is measured on the held-out transitions and what is restored.

    Least squares: with ``linear_least_squares``, the model's linear skip path is set to the
    least-squares fit of the training transitions' velocities given its drift network
    (:meth:`~sbrl.modules.NeuralSDE.fit_linear_path`) before the first step (after the
    normalisations) and again after the last (after early stopping's or the average's weights
    are loaded), and the gradient steps leave it as it is (they fit the drift network and the
    diffusion to it). Where part of the drift is affine in the model's inputs, that part is exact
    throughout: Adam moves every weight by about its learning rate per step however small the
    gradient, which on a noise-free coordinate (the rates, whose learned spread is a few 1e-5)
    is many standard deviations, and the diffusion would widen to that jitter.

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
        refit_normalization: fit the normalisations on the training transitions first (see above).
        refit_state_input: refit the fitted state input's normalisation, keeping the function (see above).
        explode_factor: divergence threshold (see above).
        progress: show a tqdm bar.
        state_space: S; transitions leaving it are dropped (see above). ``None``: all are used.
        state_box, action_box: known boxes for the inputs' normalisations (see above).
        clamp_box: the box the model's state input is clamped into (see above).
        heldout_share, patience, eval_every: early stopping (see above; share 0: none).
        recent, recent_share: recency (see above; share 0: uniform over the buffer).
        average_decay: the decay of the parameters' moving average (see above; 0: none, the last step's weights).
        linear_least_squares: set the linear path by least squares before and after the steps (see above).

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
    if not 0 <= heldout_share < 1:
        raise ValueError(f"heldout_share={heldout_share!r} is invalid: expected a number in [0, 1) (0: no early stopping).")
    patience, eval_every = check_positive_int("patience", patience), check_positive_int("eval_every", eval_every)
    if not 0 <= recent_share < 1:
        raise ValueError(f"recent_share={recent_share!r} is invalid: expected a number in [0, 1) (0: batches uniform over the buffer).")
    if not (isinstance(average_decay, (int, float)) and 0 <= average_decay < 1):
        raise ValueError(f"average_decay={average_decay!r} is invalid: expected a number in [0, 1) (0: no averaging; 0.98: about the last 50 steps).")
    if not (isinstance(recent, int) and recent >= 0):
        raise ValueError(f"recent={recent!r} is invalid: expected the number of newest transitions (an integer >= 0).")
    data, heldout, newest = None, None, None  # data None: batches are sampled from the buffer itself
    if heldout_share > 0 or state_space is not None or (recent_share > 0 and recent > 0):
        data = buffer[:]
        position = torch.arange(data.shape[0], device=data.device)
        if heldout_share > 0:
            held = position % max(2, round(1 / heldout_share)) == 0
            heldout, data, position = data[held], data[~held], position[~held]
        if state_space is not None:
            data, inside = _kept_inside(data, loss, state_space)
            position = position[inside]
            heldout = None if heldout is None else transitions_inside(heldout, loss, state_space)
        if recent_share > 0 and recent > 0:
            newest = (position >= len(buffer) - recent).nonzero().squeeze(-1)
            newest = newest if newest.numel() else None
    fit_norms = refit_normalization or (refit_normalization is None and not bool(sde.normalization_fitted))
    training = None  # the training transitions (s, a, s'), read once where the normalisation or the least squares needs them
    if fit_norms or linear_least_squares:
        everything: TensorDictBase = buffer[:] if data is None else data
        training = tuple(loss.get_input(everything, key) for key in ("observation", "action", "next_observation"))
    if fit_norms:
        sde.fit_normalization(*training, loss.dt, state_box=state_box, action_box=action_box, clamp_box=clamp_box)
    elif refit_state_input:
        seen = buffer[:] if data is None else data if heldout is None else torch.cat([data, heldout])
        sde.refit_state_normalization(loss.get_input(seen, "observation"))
    if linear_least_squares:
        sde.fit_linear_path(*training, loss.dt)
    if optimizer is None:
        optimizer = torch.optim.Adam(sde.parameters(), lr=lr)
    result = FitResult()
    guard = DivergenceGuard("model NLL", "lower the learning rate or check the data for outliers", explode_factor)
    # at most one redraw a second, postfix included: piped to a file (a Hydra log, a Slurm job) the
    # bar stays readable instead of writing a postfix update per step
    bar = tqdm(range(steps), desc="model", disable=not progress, leave=False, mininterval=1.0)
    best, best_state, waited = math.inf, None, 0
    from_newest = round(recent_share * batch_size) if newest is not None else 0
    average = AveragedModel(sde, multi_avg_fn=get_ema_multi_avg_fn(average_decay)) if average_decay > 0 else None
    # with least squares the linear path is held during the steps: Adam would move each of its weights by about the
    # learning rate per step, and the diffusion would widen to that jitter before the last solve undoes it
    held = [q for q in sde.drift_skip.parameters() if q.requires_grad] if linear_least_squares else []
    for q in held:
        q.requires_grad_(False)
    try:
        for step in bar:
            if data is None:
                batch = buffer.sample(batch_size)
            else:
                rows = torch.randint(data.shape[0], (batch_size - from_newest,), device=data.device)
                if from_newest:
                    rows = torch.cat([rows, newest[torch.randint(newest.numel(), (from_newest,), device=data.device)]])
                batch = data[rows]
            out = loss(batch)
            value = out["loss_model_nll"]
            v = guarded_step(optimizer, value, guard, step)
            if scheduler is not None:
                scheduler.step()
            if average is not None:
                average.update_parameters(sde)
            result.nll.append(v)
            if progress:
                bar.set_postfix(nll=f"{v:.3f}", refresh=False)
            if heldout is not None and (step + 1) % eval_every == 0:
                weights = None if average is None else average.module.state_dict()  # what is measured and kept: the average, if any
                score = _heldout_score(loss, heldout, weights)
                result.heldout_nll.append(score)
                if score < best:
                    best, best_state, waited = score, copy.deepcopy(sde.state_dict() if weights is None else weights), 0
                else:
                    waited += 1
                    if waited >= patience:
                        result.stopped_at = step + 1
                        break
    finally:
        for q in held:
            q.requires_grad_(True)
    if result.stopped_at is not None:
        sde.load_state_dict(best_state)
    elif average is not None:
        sde.load_state_dict(average.module.state_dict())
    if linear_least_squares:
        sde.fit_linear_path(*training, loss.dt)
    result.mse, result.pred_std = float(out["model_mse"]), float(out["model_pred_std"])
    return result
