"""Pieces the sbrl losses share: keyed inputs, freezing, the policy's action and the supermartingale increase."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from sbrl._validation import MissingKeyError, check_finite, check_last_dim
from sbrl.modules.expectation import GaussianExpectation


class KeyedInputs:
    """``get_input`` for a ``LossModule`` with ``_AcceptedKeys``: the configured key, or a clear error.

    It also keeps ``in_keys`` (every configured input key) in step with :meth:`set_keys`, through
    the ``_forward_value_estimator_keys`` hook TorchRL's ``LossModule.set_keys`` calls.
    """

    def _set_in_keys(self) -> None:
        self.in_keys = [getattr(self.tensor_keys, f.name) for f in dataclasses.fields(self.tensor_keys)]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # LossModule.set_keys calls this hook after changing tensor_keys; the sbrl losses have no
        # value estimator of their own, so it only keeps in_keys in step
        self._set_in_keys()

    def get_input(self, tensordict: TensorDictBase, field: str, default=MissingKeyError) -> torch.Tensor:
        """The input ``field`` (a name of ``_AcceptedKeys``) under its configured key.

        Raises ``MissingKeyError`` naming the key, the keys present and the ``set_keys`` fix when it
        is absent and no ``default`` is given.
        """
        key = getattr(self.tensor_keys, field)
        value = tensordict.get(key, None)
        if value is None:
            if default is not MissingKeyError:
                return default
            raise MissingKeyError(
                f"{type(self).__name__} needs the key {key!r} ({field}) in its input, which has keys "
                f"{sorted(map(str, tensordict.keys(True, True)))}; set another with loss.set_keys({field}=...)."
            )
        return value

    def get_states(self, tensordict: TensorDictBase, field: str, state_dim: int, default=MissingKeyError) -> torch.Tensor | None:
        """The states under ``field``, flattened to ``(n, state_dim)`` and checked to be finite."""
        value = self.get_input(tensordict, field, default)
        if value is None:
            return None
        name = f"{type(self).__name__} input {field!r}"
        check_last_dim(name, value, state_dim)
        check_finite(name, value)
        return value.reshape(-1, state_dim)


@contextlib.contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Hold the parameters of ``modules`` out of the graph (``requires_grad=False``), then restore each flag.

    Unlike TorchRL's ``hold_out_net`` it restores every parameter's own flag, so a user's frozen
    layers stay frozen.
    """
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    try:
        for p in params:
            p.requires_grad_(False)
        yield
    finally:
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)


def policy_action(policy, state: torch.Tensor) -> torch.Tensor:
    """The action a TensorDict policy (``observation`` -> ``action``) takes at ``state``."""
    return policy(TensorDict({"observation": state}, batch_size=state.shape[:-1])).get("action")


def supermartingale_increase(
    barrier_value, model_env, policy, states: torch.Tensor, expectation: GaussianExpectation, through_step: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``E[B(s') | s] - B(s)`` under the policy's action and the model's Gaussian step.

    With a pessimistic ensemble model env (``model_env.pessimistic``) E[B(s') | s] is the largest
    over its members.

    Returns ``(increase, stderr, outside)``, the first two of shape ``(n, 1)``, and the mask
    ``(n,)`` of states outside Su (where the supermartingale condition is required: the process is
    stopped on entering Su). With ``through_step=False`` the policy's action and the model's step
    are constants (computed under ``no_grad``), so only the barrier can receive gradients; with
    ``True`` gradients reach whatever the caller has not frozen (see :func:`frozen`).
    """
    pessimistic = getattr(model_env, "pessimistic", False) and getattr(model_env, "members", 1) > 1
    with torch.set_grad_enabled(through_step and torch.is_grad_enabled()):
        action = policy_action(policy, states)
        mean, std = model_env.member_transitions(states, action) if pessimistic else model_env.transition(states, action)
    expected, stderr = expectation(barrier_value, mean, std)
    if pessimistic:  # the worst member's E[B(s') | s] (and its stderr)
        worst = expected.argmax(0, keepdim=True)
        expected, stderr = expected.gather(0, worst).squeeze(0), stderr.gather(0, worst).squeeze(0)
    outside = ~model_env.safety_spec.is_unsafe(states)
    return expected - barrier_value(states), stderr, outside


def total_loss(out: TensorDictBase) -> torch.Tensor:
    """The objective of a loss's output: the sum of its ``loss_*`` entries (TorchRL's convention)."""
    return sum(out.get(k) for k in out.keys() if isinstance(k, str) and k.startswith("loss_"))


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values[mask]``; zero (keeping the graph) when the mask is empty."""
    chosen = values[mask]
    return chosen.mean() if chosen.numel() else values.sum() * 0.0


def masked_max(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Max of ``values[mask]``; ``-inf`` when the mask is empty."""
    chosen = values[mask]
    return chosen.max() if chosen.numel() else values.new_tensor(float("-inf"))


__all__ = [
    "KeyedInputs", "frozen", "masked_max", "masked_mean",
    "policy_action", "supermartingale_increase", "total_loss",
]
