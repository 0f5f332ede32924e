"""The policy phase: update the policy by backpropagation through imagined rollouts of the model."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict

from sbrl._validation import check_positive_float, check_positive_int
from sbrl.objectives.common import policy_action, total_loss
from sbrl.objectives.policy_loss import SoftBarrierPolicyLoss
from sbrl.objectives.value_loss import ImaginedValueLoss
from sbrl.trainers.common import DivergenceGuard, guarded_step, weights_loaded


def fit_policy(
    loss: SoftBarrierPolicyLoss,
    optimizer: torch.optim.Optimizer,
    steps: int,
    batch_size: int,
    grad_clip: float = 10.0,
    explode_factor: float = 1e3,
    start_states: Callable[[int], torch.Tensor] | None = None,
    value_loss: ImaginedValueLoss | None = None,
    value_optimizer: torch.optim.Optimizer | None = None,
) -> dict:
    """Take ``steps`` guarded steps of ``loss`` on ``batch_size`` start states each step.

    The start states come from ``start_states(step)`` (a ``(batch_size, d)`` sampler such as
    :func:`~sbrl.trainers.barrier_phase.visited_state_sampler`), by default from the model env's S0
    with its generator (``loss.model_env.rng``); the loss rolls the policy out through the model from
    them, with the model and the barrier frozen. With a ``value_loss`` (the bootstrapped phase: the
    policy loss has its ``value_network``), each policy step is followed by one step of the value
    on a fresh imagined rollout of the updated policy from the same start states (no gradient to the
    policy). Each step clips the policy's gradient norm at ``grad_clip`` and raises
    :class:`~sbrl.trainers.common.TrainingDivergedError` before applying a non-finite or exploding
    loss. Returns the last step's diagnostics (every entry of the loss's output, and of the value
    loss's prefixed ``value/``) and ``loss``.

    Example:
        >>> from sbrl.envs import SDEModelEnv, make
        >>> from sbrl.modules import DeterministicPolicy, NeuralSDE, SoftBarrier
        >>> real = make("sde2d")
        >>> model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=None, seed=0)
        >>> policy = DeterministicPolicy.from_env(real, hidden=8)
        >>> loss = SoftBarrierPolicyLoss(policy, SoftBarrier.from_spec(real.safety_spec, hidden=8), model, horizon=10)
        >>> out = fit_policy(loss, torch.optim.Adam(policy.parameters(), lr=1e-3), steps=3, batch_size=4)
        >>> "loss" in out and "imagined_return" in out
        True
    """
    steps = check_positive_int("steps", steps)
    batch_size = check_positive_int("batch_size", batch_size)
    grad_clip = check_positive_float("grad_clip", grad_clip)
    if (value_loss is None) != (loss.value_network is None) or (value_loss is None) != (value_optimizer is None):
        raise ValueError(
            "the bootstrapped policy phase needs all three of the policy loss's value_network, a value_loss and a "
            "value_optimizer (or none of them for the plain one); got "
            f"value_network={'set' if loss.value_network is not None else None}, value_loss={type(value_loss).__name__}, "
            f"value_optimizer={type(value_optimizer).__name__}."
        )
    if value_loss is not None and value_loss.value_network is not loss.value_network:
        raise ValueError("value_loss trains another network than the policy loss's value_network; pass the same ValueOperator to both.")
    guard = DivergenceGuard("policy loss", "lower policy_lr or the policy loss weights", explode_factor)
    value_guard = DivergenceGuard("value loss", "lower value_lr", explode_factor)
    spec, rng = loss.model_env.safety_spec, loss.model_env.rng
    value_out = {}
    for step in range(steps):
        start = spec.sample_initial(batch_size, rng) if start_states is None else start_states(step)
        out = loss(TensorDict({loss.tensor_keys.observation: start}, batch_size=[start.shape[0]]))
        value = guarded_step(optimizer, total_loss(out), guard, step, clip=(loss.policy.parameters(), grad_clip))
        if value_loss is not None:
            with torch.no_grad():
                traj = loss.model_env.imagine(loss.policy, start, loss.horizon)
            value_out = value_loss(traj)
            guarded_step(value_optimizer, total_loss(value_out), value_guard, step)
    result = {k: float(out[k].detach()) for k in out.keys()}
    result.update({f"value/{k}": float(v.detach()) for k, v in value_out.items()})
    result["loss"] = value
    return result


def action_change(policy, before: dict, states: torch.Tensor, half_range: torch.Tensor) -> float:
    """How far ``policy`` moved from the weights ``before`` at ``states``: the root mean square over
    states and action coordinates of the change of its action, in units of the action's half-range."""
    with torch.no_grad():
        now = policy_action(policy, states)
        with weights_loaded(policy, before):
            then = policy_action(policy, states)
    return float((((now - then) / half_range) ** 2).mean().sqrt())


def shrink_update(policy, before: dict, measure: Callable[[], float], limit: float, halvings: int = 10) -> dict:
    """A trust region by backtracking: shrink a policy update along itself until ``measure()`` is at most ``limit``.

    ``before`` is the policy's ``state_dict`` before the update; ``measure`` reads the policy as it
    stands (how far the update took it, or where it leads). If ``measure()`` exceeds ``limit``,
    the parameters are moved back along the update, ``theta = theta_before + alpha (theta_after -
    theta_before)``, with ``alpha`` halved until ``measure() <= limit`` (at most ``halvings``
    times; after that the update is dropped, ``alpha = 0``). Parameters only: buffers are left as
    the update left them.

    Returns ``measure`` (of the whole update), ``measure_limited`` (of the update kept; for a
    dropped one, ``measure()`` at ``before``) and ``step_scale`` (alpha).

    Example (the action change at some states at most 0.01, :func:`action_change`):
        >>> import copy
        >>> from sbrl.modules import DeterministicPolicy
        >>> from sbrl.envs import make
        >>> policy = DeterministicPolicy.from_env(make("sde2d"), hidden=8)
        >>> before, states = copy.deepcopy(policy.state_dict()), torch.randn(64, 2)
        >>> with torch.no_grad():
        ...     for p in policy.parameters():
        ...         _ = p.add_(0.5)
        >>> out = shrink_update(policy, before, lambda: action_change(policy, before, states, torch.ones(1)), limit=0.01)
        >>> out["measure"] > 0.01 >= out["measure_limited"], 0 < out["step_scale"] < 1
        (True, True)
    """
    if not limit >= 0:
        raise ValueError(f"limit={limit!r} is invalid: expected a number >= 0 that measure() must not exceed.")
    halvings = check_positive_int("halvings", halvings)
    value = float(measure())
    result = {"measure": value, "measure_limited": value, "step_scale": 1.0}
    if value <= limit:
        return result
    after = {name: p.detach().clone() for name, p in policy.named_parameters()}
    start = {name: before[name] for name in after}
    alpha = 1.0
    for _ in range(halvings):
        alpha /= 2
        _interpolate(policy, start, after, alpha)
        value = float(measure())
        if value <= limit:
            return {**result, "measure_limited": value, "step_scale": alpha}
    _interpolate(policy, start, after, 0.0)
    return {**result, "measure_limited": float(measure()), "step_scale": 0.0}


@torch.no_grad()
def _interpolate(policy, start: dict, end: dict, alpha: float) -> None:
    for name, p in policy.named_parameters():
        p.copy_(start[name] + alpha * (end[name] - start[name]))
