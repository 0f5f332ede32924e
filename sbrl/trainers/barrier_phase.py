"""The barrier phase: train a soft barrier with :class:`~sbrl.objectives.BarrierLoss` on imagined and state-space samples."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from sbrl._validation import check_fraction, check_positive_int
from sbrl.objectives.barrier_loss import BarrierLoss
from sbrl.objectives.common import total_loss
from sbrl.trainers.common import DivergenceGuard, guarded_step


@torch.no_grad()
def imagined_states(model_env, policy, episodes: int, horizon: int | None = None) -> torch.Tensor:
    """All states of ``episodes`` imagined rollouts of ``policy`` from S0, ``(episodes * (horizon + 1), d)``.

    Start states are drawn from the model env's S0 with its generator; the rollouts use its noise.
    """
    episodes = check_positive_int("episodes", episodes)
    start = model_env.safety_spec.sample_initial(episodes, model_env.rng)
    traj = model_env.imagine(policy, start, horizon)
    states = torch.cat((start.unsqueeze(1), traj.get(("next", "observation"))), 1)
    return states.reshape(-1, start.shape[-1])


def visited_state_sampler(
    model_env,
    policy,
    batch_size: int,
    state_space_share: float = 0.25,
    episodes: int = 64,
    refresh: int = 50,
    replay_states: torch.Tensor | None = None,
    replay_share: float = 0.0,
    uniform_from: str = "state_space",
) -> Callable[[int], torch.Tensor]:
    """A function ``step -> (batch_size, d)`` of visited states for barrier training (or policy start states).

    A share ``state_space_share`` is drawn uniformly from S (so the barrier is trained where the real
    system may go; from S0 with ``uniform_from="initial"``, as the start states of the bootstrapped
    policy phase), a share ``replay_share`` from ``replay_states`` (real states from the replay
    buffer, ``(n, d)``); the rest from a pool of imagined states of ``policy`` rebuilt every
    ``refresh`` steps from ``episodes`` rollouts.
    """
    if uniform_from not in ("state_space", "initial"):
        raise ValueError(f"uniform_from={uniform_from!r} is unknown; choose state_space (S) or initial (S0).")
    draw = model_env.safety_spec.sample_state_space if uniform_from == "state_space" else model_env.safety_spec.sample_initial
    batch_size = check_positive_int("batch_size", batch_size)
    share = check_fraction("state_space_share", state_space_share, low_open=False)
    replay_share = check_fraction("replay_share", replay_share, low_open=False)
    if share + replay_share > 1:
        raise ValueError(f"state_space_share + replay_share = {share + replay_share} is invalid: expected at most 1.")
    if replay_share and (replay_states is None or replay_states.shape[0] == 0):
        raise ValueError(f"replay_share={replay_share} needs replay_states (real states, (n, d)); got none.")
    refresh = check_positive_int("refresh", refresh)
    n_space = int(round(share * batch_size))
    n_replay = int(round(replay_share * batch_size))
    pool: list[torch.Tensor] = []

    def sample(step: int) -> torch.Tensor:
        if step % refresh == 0 or not pool:
            pool[:] = [imagined_states(model_env, policy, episodes)]
        parts = [draw(n_space, model_env.rng)] if n_space else []
        if n_replay:
            index = torch.randint(replay_states.shape[0], (n_replay,), generator=model_env.rng, device=replay_states.device)
            parts.append(replay_states[index])
        if batch_size - n_space - n_replay:
            index = torch.randint(pool[0].shape[0], (batch_size - n_space - n_replay,), generator=model_env.rng, device=pool[0].device)
            parts.append(pool[0][index])
        return torch.cat(parts)

    return sample


@dataclass
class BarrierFitResult:
    """What :func:`fit_barrier` measured: the total loss per step and the last diagnostics."""

    loss: list[float] = field(default_factory=list)
    last: dict = field(default_factory=dict)


LR_SCHEDULES = ("constant", "cosine")


def fit_barrier(
    loss: BarrierLoss,
    sample_states: Callable[[int], torch.Tensor],
    steps: int,
    optimizer: torch.optim.Optimizer | None = None,
    lr: float = 1e-3,
    explode_factor: float = 1e3,
    progress: bool = False,
    lr_schedule: str = "constant",
    final_lr_share: float = 0.01,
) -> BarrierFitResult:
    """Take ``steps`` Adam steps of ``loss`` on ``sample_states(step)``; only the barrier moves.

    ``lr_schedule="cosine"`` anneals the learning rate from its value to ``final_lr_share`` of it
    over the ``steps`` (``torch.optim.lr_scheduler.CosineAnnealingLR``), and restores
    it afterwards, so an optimizer passed in keeps its rate. A fit whose result is read (the
    evaluator's retrained barrier) should anneal: under a heavy lie weight the constant rate leaves
    the barrier oscillating.

    Raises :class:`~sbrl.trainers.common.TrainingDivergedError` before applying a step whose loss is
    non-finite or above ``explode_factor`` times the first one (plus 1e3).

    Example:
        >>> from sbrl.envs import SDEModelEnv, make
        >>> from sbrl.modules import DeterministicPolicy, NeuralSDE, SoftBarrier
        >>> real = make("sde2d")
        >>> model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=None, seed=0)
        >>> policy = DeterministicPolicy.from_env(real, hidden=8)
        >>> loss = BarrierLoss(SoftBarrier.from_spec(real.safety_spec, hidden=8), model, policy, seed=0)
        >>> result = fit_barrier(loss, visited_state_sampler(model, policy, 64, episodes=4), steps=20, lr_schedule="cosine")
        >>> len(result.loss), sorted(result.last)[:2]
        (20, ['eta_hat', 'lie_max'])
    """
    steps = check_positive_int("steps", steps)
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule={lr_schedule!r} is unknown; choose one of {LR_SCHEDULES}.")
    final_lr_share = check_fraction("final_lr_share", final_lr_share, low_open=False)
    if optimizer is None:
        optimizer = torch.optim.Adam(loss.barrier.parameters(), lr=lr)
    # the rates (and any scheduler's initial_lr) an optimizer passed in had, given back after the fit
    saved = [(group["lr"], group.get("initial_lr")) for group in optimizer.param_groups]
    schedule = None
    if lr_schedule == "cosine":
        for group in optimizer.param_groups:
            group["initial_lr"] = group["lr"]  # anneal from the current rate, not from another scheduler's start
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps, eta_min=min(r for r, _ in saved) * final_lr_share)
    result = BarrierFitResult()
    guard = DivergenceGuard("barrier loss", "lower the learning rate or the lie weight", explode_factor)
    bar = tqdm(range(steps), desc="barrier", disable=not progress, leave=False, mininterval=1.0)
    try:
        for step in bar:
            states = sample_states(step)
            out = loss(TensorDict({"observation": states}, batch_size=states.shape[:1]))
            result.loss.append(guarded_step(optimizer, total_loss(out), guard, step))
            if schedule is not None:
                schedule.step()
    finally:
        if schedule is not None:
            for group, (rate, initial) in zip(optimizer.param_groups, saved):
                group["lr"] = rate
                if initial is None:
                    group.pop("initial_lr", None)
                else:
                    group["initial_lr"] = initial
    result.last = {k: float(out[k]) for k in out.keys() if not k.startswith("loss_")}
    return result
