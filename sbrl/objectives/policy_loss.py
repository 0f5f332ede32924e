"""The policy objective of the soft-barrier method: imagined return against the barrier (the upper problem)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from sbrl._validation import check_fraction, check_positive_float, check_positive_int, check_weight
from sbrl.modules.barrier import SoftBarrier
from sbrl.modules.expectation import GaussianExpectation
from sbrl.objectives.common import KeyedInputs, frozen, masked_max, masked_mean, supermartingale_increase
from sbrl.objectives.value_loss import lambda_returns


def smooth_max(values: torch.Tensor, temperature: float) -> torch.Tensor:
    """``sum softmax(t x) x``: a smooth maximum that never exceeds the true one.

    It lies between the mean and the max and tends to the max as the temperature grows. Unlike
    ``logsumexp(t x) / t``, it adds no offset (that one exceeds the max by up to ``log(N) / t``,
    which for N = 6400 states at t = 10 is 0.88 and would swamp a barrier in (0, 1)).

    Example:
        >>> x = torch.tensor([0.1, 0.2, 0.9])
        >>> bool(smooth_max(x, 50.0) <= x.max()), round(float(smooth_max(x, 50.0)), 3)
        (True, 0.9)
    """
    return smooth_max_per_row(values.reshape(1, -1), temperature)[0]


def smooth_max_per_row(values: torch.Tensor, temperature: float) -> torch.Tensor:
    """:func:`smooth_max` of each row ``values[i]`` (all its other dimensions), shape ``(rows,)``.

    Example:
        >>> smooth_max_per_row(torch.tensor([[0.1, 0.9], [0.2, 0.3]]), 1000.0)
        tensor([0.9000, 0.3000])
    """
    flat = values.reshape(values.shape[0], -1)
    return (torch.softmax(temperature * flat, -1) * flat).sum(-1)


ETA_PENALTIES = ("square", "log")
ETA_REDUCTIONS = ("all", "trajectory")


class SoftBarrierPolicyLoss(KeyedInputs, LossModule):
    """``-J_hat / J_scale + eta_weight * eta_traj^2 + lie_weight * L_lie`` by backpropagation through the model.

    From the start states of its input the policy is rolled out in the model env's fused path
    (:meth:`~sbrl.envs.SDEModelEnv.imagine`), with the model and the barrier frozen: only the policy
    receives gradients.

    * ``J_hat``: the mean discounted imagined return with the known reward; ``J_scale`` a fixed
      normaliser (``return_scale``; by default the effective horizon (``horizon``, or at most
      ``1 / (1 - gamma)`` with a value network) times the mean ``|r|`` at the first batch of start
      states under the mid action, fixed then and kept in a buffer so checkpoints carry it).
      With a ``value_network`` the return is bootstrapped: ``J_hat`` is the mean over the rollout's
      steps of the discounted TD(lambda) returns (:func:`~sbrl.objectives.lambda_returns`,
      the actor objective of Dreamer), with the value frozen and its gradient reaching the policy
      through the imagined states; a short ``horizon`` then replaces a full-horizon rollout, and the
      start states may be any states (replayed or imagined), not only S0. The value is trained
      apart, by :class:`~sbrl.objectives.ImaginedValueLoss`.
    * ``eta_traj``: a :func:`smooth_max` of B over the imagined states (start states included),
      matching the paper's practical bound ``1 - max B``; the detached ``eta_traj`` entry is the
      true maximum. ``eta_penalty="square"`` (default) penalises ``eta_traj^2``;
      ``eta_penalty="log"`` penalises the smooth max of ``-log(1 - B)`` (from the barrier's logit),
      which equals B where B is small but keeps its gradient where B saturates near 1, so a policy
      whose imagined runs all enter Su is still pushed out (with the square, B = 1 everywhere
      gives no gradient).
      With ``unsafe_edge=w`` the term reads ``max(B(s), sigmoid(m(s) / w))`` in place of B, where
      ``m`` is the spec's signed distance into Su (:meth:`~sbrl.envs.SafetySpec.unsafe_margin`,
      ``>= 0`` exactly on Su): B is 1 on Su by definition, and this holds the policy to it where
      the learned barrier does not (on cartpole B read near 0 where the runs crossed into Su, so
      crossing cost the policy nothing). With the log penalty the floor is ``softplus(m / w)``:
      about ``exp(m / w)`` outside Su, linear in the depth inside it. The floor counts each run
      up to its first state in Su (the process stopped on entering Su, as in the bound): a run
      that went on far into Su would otherwise put the maximum at its last, deepest state, whose
      gradient runs back through the whole unstable rollout (on cartpole the policy's first 40
      steps then took the cart 178 m into Su).
    * ``L_lie``: the barrier loss's supermartingale term at the imagined states (detached), whose
      gradient reaches the policy only through its action, i.e. through the model's next states.
      With ``lie_states=k`` it is the mean over ``k`` of them drawn uniformly without replacement
      (with the model env's generator, ``model_env.rng``) at every call: an unbiased estimate of
      the same mean at a fraction of the cost (E[B(s') | s] evaluates the barrier at every
      quadrature node of every state: on sde2d, 16 nodes at 6,400 states, the largest share of a
      policy step).
    * ``L_S`` (``state_space_weight``): the mean over the imagined states of the excess beyond the
      box of S, in half-widths, summed over coordinates (0 inside S; linear, so that its pull does
      not fade at S's face). The barrier, and so every bound, is only defined on S (its input is
      clamped to the box): a policy whose runs leave S meets a barrier that reads there what it
      reads on S's face. On rocket the fastest landings left S's velocity box (speeds to 13 against
      10), the barrier read 1 there, and every bound of the exact-model run was 0.

    * ``L_D`` (``disagreement_weight``, ensembles only): the model's disagreement as a cost, the
      reward penalty of MOPO (Yu et al., 2020): at every imagined step, ``u(s, a)`` is the norm
      of the members' spread (std) of their predicted next-state means, in state units (the
      ``model/disagreement`` the loop logs), and ``L_D = disagreement_weight * sum_t gamma^t u_t /
      J_scale`` (averaged over the rollouts), so the reward becomes ``r - disagreement_weight * u``:
      the policy is kept where the members agree, away from the states where it could exploit one
      member's error.

    Keys (:meth:`set_keys`): ``observation``: the start states (any batch shape, usually S0 samples).

    Returns ``loss_return``, ``loss_eta``, ``loss_lie``, ``loss_state_space``,
    ``loss_disagreement`` (their sum is the objective) and the detached ``imagined_return`` (mean
    undiscounted return), ``eta_traj`` and ``lie_max``.

    Args:
        policy: a TensorDict policy ``observation`` -> ``action`` (e.g. :class:`~sbrl.modules.DeterministicPolicy`).
        barrier (SoftBarrier): the barrier (frozen here).
        model_env (SDEModelEnv): the model (frozen here).
        eta_weight (float >= 0): lam. Default 1.
        lie_weight (float >= 0): mu. Default 1.
        lie_margin (float >= 0): as in :class:`~sbrl.objectives.BarrierLoss`. Default 0.
        return_scale (float, optional): J_scale (see above).
        gamma (float in (0, 1]): discount. Default 1.
        horizon (int, optional): imagined steps (default: the model env's horizon).
        temperature (float > 0): of the smooth maximum. Default 50.
        eta_penalty (str): ``"square"`` or ``"log"`` (see above).
        expectation (GaussianExpectation, optional): default quadrature.
        value_network (ValueOperator, optional): a critic ``observation -> state_value`` that
            bootstraps the return after ``horizon`` steps (needs gamma < 1); ``None`` (default): the
            plain discounted sum over the rollout.
        lmbda (float in [0, 1]): TD(lambda) mixing of the bootstrapped return. Default 0.95.
        eta_reduction (str): ``"all"`` (default): the smooth maximum over all imagined states of the
            batch (the paper's max B, whose gradient reaches only the few worst states);
            ``"trajectory"``: the mean over trajectories of each one's smooth maximum, so every
            imagined run that nears Su is pushed back (a surrogate: it never exceeds the max).
        state_space_weight (float >= 0): the weight of ``L_S`` (see above). Default 0 (off).
        state_space_margin (float in [0, 1)): ``L_S`` starts this share of each half-width inside
            S's face, so that the runs keep off the face, where the barrier is trained least.
            Default 0.
        unsafe_edge (float > 0, optional): the width ``w`` (in the units of Su's coordinates) of
            the floor on Su (see above); ``None`` (default): B alone.
        lie_states (int, optional): imagined states drawn for ``L_lie`` at each call (see above);
            ``None`` (default): all of them. ``lie_max`` is then the largest increase over the
            drawn states.
        disagreement_weight (float >= 0): the weight of ``L_D`` (see above), in reward units per
            state unit; it needs an ensemble model (``model_env.members > 1``). Default 0 (off).

    Example:
        >>> from sbrl.envs import SDEModelEnv, make
        >>> from sbrl.modules import DeterministicPolicy, NeuralSDE, SoftBarrier
        >>> real = make("sde2d")
        >>> model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
        >>> policy = DeterministicPolicy.from_env(real, hidden=8)
        >>> loss = SoftBarrierPolicyLoss(policy, SoftBarrier.from_spec(real.safety_spec, hidden=8), model, horizon=5)
        >>> out = loss(TensorDict({"observation": real.safety_spec.sample_initial(16)}, [16]))
        >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
        >>> all(p.grad is not None for p in policy.parameters())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            observation (NestedKey): the start states of the imagined rollouts. Defaults to ``"observation"``.
        """

        observation: NestedKey = "observation"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_return", "loss_eta", "loss_lie", "loss_state_space", "loss_disagreement", "imagined_return", "eta_traj", "lie_max"]

    def __init__(
        self,
        policy,
        barrier: SoftBarrier,
        model_env,
        *,
        eta_weight: float = 1.0,
        lie_weight: float = 1.0,
        lie_margin: float = 0.0,
        return_scale: float | None = None,
        gamma: float = 1.0,
        horizon: int | None = None,
        temperature: float = 50.0,
        eta_penalty: str = "square",
        expectation: GaussianExpectation | None = None,
        value_network=None,
        lmbda: float = 0.95,
        eta_reduction: str = "all",
        state_space_weight: float = 0.0,
        state_space_margin: float = 0.0,
        lie_states: int | None = None,
        unsafe_edge: float | None = None,
        disagreement_weight: float = 0.0,
    ):
        super().__init__()
        self._set_in_keys()
        if not isinstance(barrier, SoftBarrier):
            raise TypeError(f"barrier must be a sbrl.modules.SoftBarrier, got {type(barrier).__name__}.")
        self.policy = policy
        self.barrier = barrier
        self.model_env = model_env
        self.eta_weight = check_weight("eta_weight", eta_weight)
        self.lie_weight = check_weight("lie_weight", lie_weight)
        self.lie_margin = check_weight("lie_margin", lie_margin)
        scale = float("nan") if return_scale is None else check_positive_float("return_scale", return_scale)
        self.register_buffer("return_scale", torch.tensor(scale))
        self.gamma = check_fraction("gamma", gamma)
        self.horizon = model_env.horizon if horizon is None else check_positive_int("horizon", horizon)
        self.temperature = check_positive_float("temperature", temperature)
        if eta_penalty not in ETA_PENALTIES:
            raise ValueError(f"eta_penalty={eta_penalty!r} is unknown; choose one of {ETA_PENALTIES}.")
        self.eta_penalty = eta_penalty
        self.expectation = expectation if expectation is not None else GaussianExpectation()
        self.register_buffer("discount", self.gamma ** torch.arange(self.horizon, dtype=torch.float32))
        self.lmbda = check_fraction("lmbda", lmbda, low_open=False)
        if value_network is not None:
            if not callable(getattr(value_network, "module", None)):
                raise TypeError(f"value_network must be a TorchRL ValueOperator (with a .module), got {type(value_network).__name__}.")
            if self.gamma >= 1:
                raise ValueError("gamma=1 is invalid with a value_network: expected gamma < 1 (e.g. 0.97), since imagined rollouts carry no time-to-go.")
        self.value_network = value_network
        if eta_reduction not in ETA_REDUCTIONS:
            raise ValueError(f"eta_reduction={eta_reduction!r} is unknown; choose one of {ETA_REDUCTIONS}.")
        self.eta_reduction = eta_reduction
        self.state_space_weight = check_weight("state_space_weight", state_space_weight)
        if not 0 <= state_space_margin < 1:
            raise ValueError(f"state_space_margin={state_space_margin!r} is invalid: expected a share of S's half-widths in [0, 1), e.g. 0.2.")
        self.state_space_margin = float(state_space_margin)
        self.lie_states = None if lie_states is None else check_positive_int("lie_states", lie_states)
        self.unsafe_edge = None if unsafe_edge is None else check_positive_float("unsafe_edge", unsafe_edge)
        self.disagreement_weight = check_weight("disagreement_weight", disagreement_weight)
        if self.disagreement_weight and int(getattr(model_env, "members", 1)) < 2:
            raise ValueError(
                f"disagreement_weight={disagreement_weight!r} needs an ensemble model (members > 1), but the model env has "
                f"{int(getattr(model_env, 'members', 1))} member; set it to 0, or use an ensemble (algo.networks.model_members=5)."
            )

    def effective_horizon(self) -> float:
        """The steps the return sums over: ``horizon``, or with a value network ``min(model horizon, 1 / (1 - gamma))``."""
        if self.value_network is None:
            return float(self.horizon)
        return min(float(self.model_env.horizon), 1.0 / (1.0 - self.gamma))


    @torch.no_grad()
    def _fix_return_scale(self, start: torch.Tensor) -> None:
        env = self.model_env
        mid = ((env.action_low + env.action_high) / 2).expand(*start.shape[:-1], -1)
        typical = env.safety_spec.reward(start, mid).abs().mean()
        self.return_scale.fill_(float(typical.clamp_min(1e-6)) * self.effective_horizon())

    def _return(self, rewards: torch.Tensor, next_states: torch.Tensor) -> torch.Tensor:
        discount = self.discount.to(rewards)
        if self.value_network is None:
            return (rewards * discount).sum(-1).mean()
        returns = lambda_returns(self.value_network.module, rewards, next_states, self.gamma, self.lmbda).squeeze(-1)
        return (returns * discount).sum(-1).mean() / discount.sum()

    def _eta_term(self, b: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        values = b if self.eta_penalty == "square" else self.barrier.neg_log_complement(states)
        if self.unsafe_edge is not None:
            margin = self.model_env.safety_spec.unsafe_margin(states)              # (*batch, T+1)
            entered = margin >= 0
            stopped = (torch.cumsum(entered.to(torch.int32), -1) - entered.to(torch.int32)) > 0   # after the first entry
            depth = (margin / self.unsafe_edge).unsqueeze(-1)
            floor = torch.sigmoid(depth) if self.eta_penalty == "square" else torch.nn.functional.softplus(depth)
            values = torch.maximum(values, floor * (~stopped).unsqueeze(-1))
        if self.eta_reduction == "all":
            top = smooth_max(values, self.temperature)
        else:
            top = smooth_max_per_row(values, self.temperature)
        return (top**2 if self.eta_penalty == "square" else top).mean()

    def _state_space_term(self, states: torch.Tensor) -> torch.Tensor:
        if not self.state_space_weight:
            return states.new_zeros(())
        low, high = (x.to(states) for x in self.model_env.safety_spec.state_box())
        half = ((high - low) / 2).clamp_min(1e-6)
        excess = torch.relu((states - (low + high) / 2).abs() - (1 - self.state_space_margin) * half) / half
        return self.state_space_weight * excess.sum(-1).mean()

    def _disagreement_term(self, traj: TensorDictBase) -> torch.Tensor:
        """``L_D``: the discounted sum of the members' disagreement along the imagined rollouts, over ``J_scale``."""
        if not self.disagreement_weight:
            return self.return_scale.new_zeros(())
        spread = self.model_env.member_spread(traj.get("observation"), traj.get("action"))         # (N, T)
        penalty = (spread * self.discount.to(spread)).sum(-1).mean()
        return self.disagreement_weight * penalty / self.return_scale

    def _lie_inputs(self, visited: torch.Tensor) -> torch.Tensor:
        """The states of ``L_lie``: all of ``visited`` ``(n, d)``, or ``lie_states`` of them drawn without replacement."""
        if self.lie_states is None or self.lie_states >= visited.shape[0]:
            return visited
        rng = self.model_env.rng
        chosen = torch.randperm(visited.shape[0], generator=rng, device=rng.device)[: self.lie_states]
        return visited[chosen.to(visited.device)]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        start = self.get_states(tensordict, "observation", self.barrier.state_dim)
        if not bool(torch.isfinite(self.return_scale)):
            self._fix_return_scale(start)
        held = (self.model_env.sde, self.barrier) + (() if self.value_network is None else (self.value_network,))
        with frozen(*held):
            traj = self.model_env.imagine(self.policy, start, self.horizon)
            rewards = traj.get(("next", "reward")).squeeze(-1)                      # (N, T)
            discounted = self._return(rewards, traj.get(("next", "observation")))
            states = torch.cat((start.unsqueeze(1), traj.get(("next", "observation"))), 1)  # (N, T+1, d)
            b = self.barrier.value(states)
            disagreement = self._disagreement_term(traj)
            increase, _, outside = supermartingale_increase(
                self.barrier.value, self.model_env, self.policy,
                self._lie_inputs(traj.get("observation").detach().reshape(-1, start.shape[-1])), self.expectation,
            )
        lie = masked_mean(torch.relu(increase + self.lie_margin).squeeze(-1), outside)
        return TensorDict(
            {
                "loss_return": -discounted / self.return_scale,
                "loss_eta": self.eta_weight * self._eta_term(b, states),
                "loss_lie": self.lie_weight * lie,
                "loss_state_space": self._state_space_term(states),
                "loss_disagreement": disagreement,
                "imagined_return": rewards.detach().sum(-1).mean(),
                "eta_traj": b.detach().max(),
                "lie_max": masked_max(increase.detach().squeeze(-1), outside),
            },
            batch_size=[],
        )
