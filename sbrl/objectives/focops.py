"""FOCOPS (Zhang, Vuong and Ross 2020): the first-order constrained policy update, as a TorchRL loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from sbrl._validation import check_positive_float, check_weight
from sbrl.modules.lagrange import LagrangeMultiplier, check_multiplier
from sbrl.objectives.common import KeyedInputs
from sbrl.objectives.ppo_lagrangian import cost_critic_loss, normalized_advantages


def gaussian_kl(loc: torch.Tensor, scale: torch.Tensor, old_loc: torch.Tensor, old_scale: torch.Tensor) -> torch.Tensor:
    """``KL(N(loc, scale) || N(old_loc, old_scale))`` summed over the last dimension.

    For the tanh-squashed policy this is also the KL of the squashed distributions (KL is invariant
    under a bijection of the sample space).

    Example:
        >>> float(gaussian_kl(torch.zeros(1, 1), torch.ones(1, 1), torch.ones(1, 1), torch.ones(1, 1)))
        0.5
    """
    kl = torch.log(old_scale / scale) + (scale.pow(2) + (loc - old_loc).pow(2)) / (2 * old_scale.pow(2)) - 0.5
    return kl.sum(-1)


class FOCOPSLoss(KeyedInputs, LossModule):
    """FOCOPS's policy loss ``mean[(KL(pi || pi_old) - ratio (A_r - nu A_c) / lam) * 1{KL <= delta}]`` and both critics'.

    As in the reference code: ``lam`` is the temperature (1.5), ``nu`` the cost multiplier (a
    :class:`~sbrl.modules.LagrangeMultiplier` with the ``"gradient"`` rule, lr 0.01, at most 2,
    updated outside the loss from the measured cumulative cost), ``delta`` the per-state KL bound
    (0.02) beyond which a state's term is dropped; the reward advantage is standardised and the
    cost advantage centred over the batch. The old policy's ``loc`` and ``scale`` must be stored
    in the batch (under ``old_loc`` / ``old_scale``) before the first update.

    Keys (:meth:`set_keys`): ``action``, ``action_log_prob`` (the old policy's), ``old_loc``,
    ``old_scale``, ``advantage``, ``cost_advantage``, ``value``/``value_target`` (reward critic),
    ``cost_value``/``cost_value_target``.

    Returns ``loss_objective``, ``loss_critic``, ``loss_cost_critic`` and the diagnostics
    ``lagrange_multiplier`` (nu), ``kl`` (mean KL to the old policy) and ``kl_clip_fraction``
    (share of states beyond the bound).

    Args:
        actor (ProbabilisticActor): the Gaussian policy (``loc``, ``scale`` before the tanh).
        critic, cost_critic (ValueOperator): the reward and cost critics.
        multiplier (LagrangeMultiplier): nu.
        temperature (float > 0): lam. Default 1.5.
        kl_bound (float > 0): delta. Default 0.02.
        critic_coeff (float): weight of both critics' losses. Default 0.5.

    Example:
        >>> from sbrl.envs import make
        >>> from sbrl.modules.gaussian_policy import make_gaussian_actor, make_value_network
        >>> env = make("cartpole", batch_size=4, seed=0)
        >>> actor = make_gaussian_actor(env, hidden=8)
        >>> loss = FOCOPSLoss(actor, make_value_network(env, hidden=8), make_value_network(env, hidden=8, out_key="cost_value"),
        ...                   LagrangeMultiplier(limit=-60.0, rule="gradient", initial=0.0, lr=0.01, max_value=2.0))
        >>> with torch.no_grad():
        ...     td = env.rollout(5, actor, break_when_any_done=False)
        >>> td.update({"old_loc": td["loc"], "old_scale": td["scale"], "advantage": torch.randn(4, 5, 1),
        ...            "value_target": torch.randn(4, 5, 1), "cost_advantage": torch.randn(4, 5, 1),
        ...            "cost_value_target": torch.randn(4, 5, 1)})  # doctest: +ELLIPSIS
        TensorDict(...)
        >>> out = loss(td)
        >>> float(out["kl"]) == 0.0, sorted(k for k in out.keys() if k.startswith("loss_"))
        (True, ['loss_cost_critic', 'loss_critic', 'loss_objective'])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            action (NestedKey): Defaults to ``"action"``.
            sample_log_prob (NestedKey): the old policy's log-probability. Defaults to ``"action_log_prob"``.
            old_loc, old_scale (NestedKey): the old policy's Gaussian. Default ``"old_loc"``, ``"old_scale"``.
            advantage, cost_advantage (NestedKey): GAE advantages. Defaults ``"advantage"``, ``"cost_advantage"``.
            value, value_target (NestedKey): the reward critic. Defaults ``"state_value"``, ``"value_target"``.
            cost_value, cost_value_target (NestedKey): the cost critic. Defaults ``"cost_value"``, ``"cost_value_target"``.
        """

        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"
        old_loc: NestedKey = "old_loc"
        old_scale: NestedKey = "old_scale"
        advantage: NestedKey = "advantage"
        cost_advantage: NestedKey = "cost_advantage"
        value: NestedKey = "state_value"
        value_target: NestedKey = "value_target"
        cost_value: NestedKey = "cost_value"
        cost_value_target: NestedKey = "cost_value_target"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, actor, critic, cost_critic, multiplier: LagrangeMultiplier, *, temperature: float = 1.5,
                 kl_bound: float = 0.02, critic_coeff: float = 0.5):
        super().__init__()
        self._set_in_keys()
        self.actor, self.critic, self.cost_critic, self.multiplier = actor, critic, cost_critic, check_multiplier(multiplier)
        self.temperature = check_positive_float("temperature", temperature)
        self.kl_bound = check_positive_float("kl_bound", kl_bound)
        self.critic_coeff = check_weight("critic_coeff", critic_coeff)


    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        nu = self.multiplier.value
        td = tensordict.copy()
        dist = self.actor.get_dist(td)
        log_prob = dist.log_prob(self.get_input(td, "action"))
        old_log_prob = self.get_input(td, "sample_log_prob")
        ratio = torch.exp(log_prob - old_log_prob.reshape(log_prob.shape))
        params = self.actor.module[0](td.select(*self.actor.module[0].in_keys).copy())
        kl = gaussian_kl(params.get("loc"), params.get("scale"), self.get_input(td, "old_loc"), self.get_input(td, "old_scale"))
        reward_adv, cost_adv = normalized_advantages(self.get_input(td, "advantage"), self.get_input(td, "cost_advantage"))
        combined = (reward_adv - nu * cost_adv).reshape(ratio.shape)
        inside = (kl.detach() <= self.kl_bound).to(ratio.dtype)
        objective = ((kl - ratio * combined / self.temperature) * inside).mean()
        value = self.critic(td.select(*self.critic.in_keys).copy()).get(keys.value)
        loss_critic = (value - self.get_input(td, "value_target")).pow(2).mean()
        return TensorDict(
            {
                "loss_objective": objective,
                "loss_critic": self.critic_coeff * loss_critic,
                "loss_cost_critic": self.critic_coeff * cost_critic_loss(self.cost_critic, td, keys.cost_value, keys.cost_value_target),
                "lagrange_multiplier": torch.tensor(nu),
                "kl": kl.detach().mean(),
                "kl_clip_fraction": 1.0 - inside.mean(),
            },
            batch_size=[],
        )
