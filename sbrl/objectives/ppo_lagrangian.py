"""PPO-Lagrangian: TorchRL's clipped PPO surrogate on the Lagrangian advantage, plus a cost critic."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import ClipPPOLoss, LossModule

from sbrl._validation import check_weight
from sbrl.modules.lagrange import LagrangeMultiplier, check_multiplier
from sbrl.objectives.common import KeyedInputs


def normalized_advantages(reward_advantage: torch.Tensor, cost_advantage: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The reward advantage standardised and the cost advantage centred over the batch (as OmniSafe does).

    Example:
        >>> a, c = normalized_advantages(torch.tensor([1.0, 3.0]), torch.tensor([2.0, 4.0]))
        >>> [round(v, 4) for v in a.tolist()], c.tolist()
        ([-0.7071, 0.7071], [-1.0, 1.0])
    """
    a = (reward_advantage - reward_advantage.mean()) / (reward_advantage.std() + 1e-8)
    return a, cost_advantage - cost_advantage.mean()


def cost_critic_loss(cost_critic, tensordict: TensorDictBase, value_key: NestedKey, target_key: NestedKey) -> torch.Tensor:
    """The squared error of the cost critic against its GAE value target."""
    predicted = cost_critic(tensordict.select(*cost_critic.in_keys).copy()).get(value_key)
    return (predicted - tensordict.get(target_key)).pow(2).mean()


class PPOLagrangianLoss(KeyedInputs, LossModule):
    """PPO-L: ``ClipPPOLoss`` on ``(A_r - lam A_c) / (1 + lam)``, the reward critic's loss and a cost critic's.

    The advantages come from two TorchRL ``GAE`` modules run before the loss (the cost one with its
    keys remapped to the cost signal and ``cost_value``); the multiplier ``lam`` is a
    :class:`~sbrl.modules.LagrangeMultiplier` updated outside the loss from the measured cost (it
    is a submodule, so the loss's ``state_dict`` carries it). The reward advantage is standardised
    and the cost advantage centred over the batch before they are combined.

    Keys (:meth:`set_keys`): ``advantage``, ``cost_advantage``, ``cost_value``, ``cost_value_target``;
    the PPO keys (``value_target``, ``action_log_prob``, ...) are those of the inner ``ClipPPOLoss``
    (``loss.ppo.set_keys``).

    Returns ``loss_objective``, ``loss_critic``, ``loss_entropy`` (from ``ClipPPOLoss``),
    ``loss_cost_critic`` and the diagnostics ``lagrange_multiplier``, ``kl_approx``,
    ``clip_fraction`` and ``entropy``.

    Args:
        actor (ProbabilisticActor): the Gaussian policy.
        critic, cost_critic (ValueOperator): the reward and cost critics.
        multiplier (LagrangeMultiplier): lam.
        clip_epsilon (float): PPO's clip. Default 0.2.
        entropy_coeff (float): Default 0.0.
        critic_coeff (float): weight of both critics' losses. Default 0.5.

    Example:
        >>> from sbrl.envs import make
        >>> from sbrl.modules.gaussian_policy import make_gaussian_actor, make_value_network
        >>> env = make("sde2d", batch_size=4, seed=0)
        >>> actor, critic = make_gaussian_actor(env, hidden=8), make_value_network(env, hidden=8)
        >>> loss = PPOLagrangianLoss(actor, critic, make_value_network(env, hidden=8, out_key="cost_value"),
        ...                          LagrangeMultiplier(limit=0.0))
        >>> with torch.no_grad():
        ...     td = env.rollout(5, actor, break_when_any_done=False)
        >>> td.update({"advantage": torch.randn(4, 5, 1), "value_target": torch.randn(4, 5, 1),
        ...            "cost_advantage": torch.randn(4, 5, 1), "cost_value_target": torch.randn(4, 5, 1)})  # doctest: +ELLIPSIS
        TensorDict(...)
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss_"))
        ['loss_cost_critic', 'loss_critic', 'loss_entropy', 'loss_objective']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            advantage (NestedKey): the reward advantage (GAE). Defaults to ``"advantage"``.
            cost_advantage (NestedKey): the cost advantage (GAE on the cost signal). Defaults to ``"cost_advantage"``.
            cost_value (NestedKey): the cost critic's output. Defaults to ``"cost_value"``.
            cost_value_target (NestedKey): its GAE target. Defaults to ``"cost_value_target"``.
        """

        advantage: NestedKey = "advantage"
        cost_advantage: NestedKey = "cost_advantage"
        cost_value: NestedKey = "cost_value"
        cost_value_target: NestedKey = "cost_value_target"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    COMBINED = "lagrangian_advantage"

    def __init__(self, actor, critic, cost_critic, multiplier: LagrangeMultiplier, *, clip_epsilon: float = 0.2,
                 entropy_coeff: float = 0.0, critic_coeff: float = 0.5):
        super().__init__()
        self._set_in_keys()
        self.ppo = ClipPPOLoss(
            actor, critic, clip_epsilon=clip_epsilon, entropy_coeff=check_weight("entropy_coeff", entropy_coeff),
            critic_coeff=check_weight("critic_coeff", critic_coeff), loss_critic_type="l2", normalize_advantage=False,
        )
        self.ppo.set_keys(advantage=self.COMBINED)
        self.cost_critic = cost_critic
        self.multiplier = check_multiplier(multiplier)
        self.critic_coeff = float(critic_coeff)


    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        lam = self.multiplier.value
        reward_adv, cost_adv = normalized_advantages(self.get_input(tensordict, "advantage"), self.get_input(tensordict, "cost_advantage"))
        td = tensordict.copy()
        td.set(self.COMBINED, (reward_adv - lam * cost_adv) / (1.0 + lam))
        out = self.ppo(td)
        keys = self.tensor_keys
        result = TensorDict(
            {k: out.get(k) for k in ("loss_objective", "loss_critic", "loss_entropy") if k in out.keys()}, batch_size=[]
        )
        result.set("loss_cost_critic", self.critic_coeff * cost_critic_loss(self.cost_critic, td, keys.cost_value, keys.cost_value_target))
        for k in ("kl_approx", "clip_fraction", "entropy"):
            if k in out.keys():
                result.set(k, out.get(k).detach())
        result.set("lagrange_multiplier", torch.tensor(lam))
        return result
