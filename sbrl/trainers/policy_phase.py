"""The policy phase: update the policy by backpropagation through imagined rollouts of the model."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from sbrl._validation import check_positive_float, check_positive_int
from sbrl.objectives.common import total_loss
from sbrl.objectives.policy_loss import SoftBarrierPolicyLoss
from sbrl.trainers.common import DivergenceGuard, guarded_step


def fit_policy(
    loss: SoftBarrierPolicyLoss,
    optimizer: torch.optim.Optimizer,
    steps: int,
    batch_size: int,
    grad_clip: float = 10.0,
    explode_factor: float = 1e3,
) -> dict:
    """Take ``steps`` guarded steps of ``loss`` on ``batch_size`` start states drawn from S0 each step.

    The start states come from the model env's S0 with its generator (``loss.model_env.rng``); the
    loss rolls the policy out through the model from them, with the model and the barrier frozen.
    Each step clips the policy's gradient norm at ``grad_clip`` and raises
    :class:`~sbrl.trainers.common.TrainingDivergedError` before applying a non-finite or exploding
    loss. Returns the last step's diagnostics (every entry of the loss's output) and ``loss``.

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
    guard = DivergenceGuard("policy loss", "lower policy_lr or the policy loss weights", explode_factor)
    spec, rng = loss.model_env.safety_spec, loss.model_env.rng
    for step in range(steps):
        start = spec.sample_initial(batch_size, rng)
        out = loss(TensorDict({loss.tensor_keys.observation: start}, batch_size=[batch_size]))
        value = guarded_step(optimizer, total_loss(out), guard, step, clip=(loss.policy.parameters(), grad_clip))
    result = {k: float(out[k].detach()) for k in out.keys()}
    result["loss"] = value
    return result
