"""The critic of the bootstrapped policy phase: a state value regressed on TD(lambda) returns of imagined rollouts."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import td_lambda_return_estimate

from sbrl._validation import check_fraction
from sbrl.objectives.common import KeyedInputs


def lambda_returns(value_network, reward: torch.Tensor, next_observation: torch.Tensor, gamma: float, lmbda: float) -> torch.Tensor:
    """TD(lambda) returns ``(*batch, T, 1)`` of trajectories ``(*batch, T, ...)`` bootstrapped by ``value_network``.

    ``value_network`` maps states to values (a tensor function: a TorchRL ``ValueOperator``'s
    ``module``); the trajectories do not terminate inside (the real episodes run to their horizon),
    so the last step bootstraps with the value of the last state. Gradients flow through the
    rewards and the next states (freeze the value network's parameters to keep them out).
    """
    next_value = value_network(next_observation)
    reward = reward if reward.shape == next_value.shape else reward.unsqueeze(-1)
    done = torch.zeros_like(next_value, dtype=torch.bool)
    return td_lambda_return_estimate(gamma, lmbda, next_value, reward, done, done, time_dim=-2)


class ImaginedValueLoss(KeyedInputs, LossModule):
    """``0.5 * mean (V(s_t) - G_t^lambda)^2`` over trajectories, with detached TD(lambda) targets.

    The targets :func:`lambda_returns` use the same network, detached (as TorchRL's
    ``DreamerValueLoss`` does with its imagined rollouts). The trajectories are any
    ``(*batch, T)`` tensordict with the keys below: the model env's
    :meth:`~sbrl.envs.SDEModelEnv.imagine`, an ``env.rollout`` of it, or a real collector batch of
    whole trajectories.

    Keys (:meth:`set_keys`): ``observation`` (s_t), ``next_observation`` (s_{t+1}, default
    ``("next", "observation")``), ``reward`` (r_t, default ``("next", "reward")``).

    Returns ``loss_value`` and the detached ``value_mean`` and ``target_mean``.

    Args:
        value_network: a TorchRL ``ValueOperator`` ``observation -> state_value`` (e.g.
            :func:`~sbrl.modules.make_value_network`); its ``module`` maps states to values.
        gamma (float in (0, 1)): discount; a value of the remaining return needs gamma < 1 here,
            since the imagined rollouts carry no time-to-go.
        lmbda (float in [0, 1]): the TD(lambda) mixing. Default 0.95.

    Example:
        >>> from sbrl.envs import KnownModelEnv, make
        >>> from sbrl.modules import DeterministicPolicy, make_value_network
        >>> model = KnownModelEnv.from_env(make("sde2d"), seed=0)
        >>> value = make_value_network(model, hidden=16)
        >>> loss = ImaginedValueLoss(value, gamma=0.95)
        >>> traj = model.imagine(DeterministicPolicy.from_env(model, hidden=8), model.safety_spec.sample_initial(8), 5)
        >>> out = loss(traj)
        >>> out["loss_value"].backward()
        >>> all(p.grad is not None for p in value.parameters())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            observation (NestedKey): s_t. Defaults to ``"observation"``.
            next_observation (NestedKey): s_{t+1}. Defaults to ``("next", "observation")``.
            reward (NestedKey): r_t. Defaults to ``("next", "reward")``.
        """

        observation: NestedKey = "observation"
        next_observation: NestedKey = ("next", "observation")
        reward: NestedKey = ("next", "reward")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_value", "value_mean", "target_mean"]

    def __init__(self, value_network, *, gamma: float, lmbda: float = 0.95):
        super().__init__()
        self._set_in_keys()
        if not hasattr(value_network, "module") or not callable(value_network.module):
            raise TypeError(f"value_network must be a TorchRL ValueOperator (with a .module), got {type(value_network).__name__}.")
        self.value_network = value_network
        self.gamma = check_fraction("gamma", gamma)
        if self.gamma >= 1:
            raise ValueError("gamma=1 is invalid for a bootstrapped value: expected gamma < 1 (e.g. 0.97), since imagined rollouts carry no time-to-go.")
        self.lmbda = check_fraction("lmbda", lmbda, low_open=False)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.ndim < 1:
            raise ValueError(f"ImaginedValueLoss needs trajectories with a time dimension (batch shape (*batch, T)), got batch shape {tuple(tensordict.batch_size)}.")
        state_dim = self.value_network.module.center.numel() if hasattr(self.value_network.module, "center") else None
        obs = self.get_input(tensordict, "observation")
        nxt = self.get_input(tensordict, "next_observation")
        reward = self.get_input(tensordict, "reward")
        for field, value in (("observation", obs), ("next_observation", nxt)):
            if state_dim is not None and value.shape[-1] != state_dim:
                raise ValueError(f"ImaginedValueLoss input {field!r} has last dimension {value.shape[-1]}, expected the state size {state_dim}.")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"ImaginedValueLoss input {field!r} holds non-finite states; check the model's rollouts.")
        with torch.no_grad():
            target = lambda_returns(self.value_network.module, reward.detach(), nxt.detach(), self.gamma, self.lmbda)
        value = self.value_network.module(obs.detach())
        return TensorDict(
            {
                "loss_value": 0.5 * (value - target).pow(2).mean(),
                "value_mean": value.detach().mean(),
                "target_mean": target.mean(),
            },
            batch_size=[],
        )


__all__ = ["ImaginedValueLoss", "lambda_returns"]
