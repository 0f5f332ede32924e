"""The soft-barrier loss: small on S0, one on Su, a supermartingale along the model (the lower problem)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from sbrl._validation import check_positive_float, check_positive_int, check_weight
from sbrl.envs.safe_control_env import seed_generator
from sbrl.modules.barrier import SoftBarrier
from sbrl.modules.expectation import GaussianExpectation
from sbrl.objectives.common import KeyedInputs, masked_max, masked_mean, supermartingale_increase


UNSAFE_LOSSES = ("linear", "log")
INITIAL_LOSSES = ("linear", "log")


class BarrierLoss(KeyedInputs, LossModule):
    """``w0 mean B(S0) + wu mean(-log B(Su)) + wl mean relu(E[B(s') | s] - B(s) + margin)``.

    (``initial_loss="log"`` puts ``mean -log(1 - B(S0))`` in place of the first term; with
    ``visited_weight`` > 0 a fourth term ``wv mean -log(1 - B)`` over the visited states outside Su
    is added.)

    The conditional expectation is that of the model env's Gaussian step under the policy's action
    (:class:`~sbrl.modules.GaussianExpectation`, quadrature by default), over the visited states
    that lie outside Su. Only the barrier receives gradients: the policy's actions and the model's
    step are computed under ``torch.no_grad``.

    Keys (:meth:`set_keys`): ``observation`` (the visited states: imagined, replayed or sampled from
    S; any batch shape), ``initial_observation`` and ``unsafe_observation`` (S0 and Su samples; when
    absent from the input, ``num_initial`` and ``num_unsafe`` are drawn from the model env's safety
    spec with the loss's own generator).

    Returns ``loss_initial``, ``loss_unsafe``, ``loss_lie``, ``loss_visited`` (their sum is the objective) and the
    detached diagnostics ``eta_hat`` (max B on the S0 samples), ``unsafe_min`` (min B on the Su
    samples: lam_u), ``lie_max`` (the largest increase), ``lie_violation_rate`` (share of visited
    states whose increase exceeds ``lie_tolerance``), ``lie_stderr`` (the expectation's mean
    standard error: zero for quadrature) and ``lie_weight``.

    The weight of ``loss_lie`` follows a violation-driven schedule when ``adaptive_lie_weight``: in
    every call with gradients enabled whose ``lie_max`` exceeds ``lie_tolerance`` it is multiplied
    by ``lie_weight_growth`` (up to ``lie_weight_max``). It is a buffer, so checkpoints carry it.

    Args:
        barrier (SoftBarrier): the barrier being trained.
        model_env (SDEModelEnv): the model (frozen here) and the safety spec.
        policy: the policy whose closed loop the condition is about (frozen here).
        initial_weight, unsafe_weight, lie_weight (float >= 0): w0, wu and the initial wl.
        lie_margin (float >= 0): required decrease per step (the paper's eps). Default 0.
        lie_tolerance (float > 0): the increase counted as a violation. Default 1e-4.
        adaptive_lie_weight (bool): the schedule above. Default ``True``.
        lie_weight_growth (float >= 1), lie_weight_max (float > 0): the schedule. Defaults 1.02, 1e4.
            The cap trades the certificate against the barrier's use as the policy's penalty: the
            closed-form 1-D test (``tests/test_barrier_method.py``) needs the high cap for a valid
            bound, while inside Algorithm 1 a high weight can drive B towards 0 on the part of Su
            next to the policy's runs, so ``sbrl-train`` caps it at 100 (``algo.barrier``) and its
            final bound retrains with a fixed weight (``algo.bound.loss``).
        num_initial, num_unsafe (int): S0 / Su samples drawn per call when the input has none.
        unsafe_loss (str): ``"log"`` (default): ``-log B`` on Su; ``"linear"``: the paper's
            ``1 - B``. The log term keeps a gradient where B is small; with the linear term and a
            high lie weight the sigmoid saturates and B collapses to 0 on S0 and Su alike (an
            invalid bound on the closed-form 1-D test).
        visited_unsafe (bool): the unsafe term also covers the visited states that lie in Su
            (imagined or replayed states past the boundary), not only the uniform Su samples. Where
            Su is large (cartpole: x <= -0.75 with every other coordinate free) its uniform samples
            rarely fall where the policy's runs cross, and the lie term then drives B towards 0 in
            that part of Su, so the policy's
            runs into Su go unpenalised. Default ``False``.
        initial_loss (str): ``"linear"`` (default): ``B`` on S0, the paper's term; ``"log"``:
            ``-log(1 - B)`` (the softplus of the barrier's logit), which equals B where B is small
            but keeps its gradient where the sigmoid saturates at 1: with the linear term a barrier
            pushed to B = 1 everywhere by a heavy lie weight (a trivial supermartingale) has no
            gradient back, which ended rocket runs with eta = 1 from their second iteration.
        visited_weight (float >= 0): ``wv``, the weight of ``mean -log(1 - B)`` over the visited
            states outside Su. Default 0 (off: the paper's three terms). Nothing else pulls B down
            away from S0, and where B has saturated at 1 along a stretch of visited states the lie
            term cannot either: its gradient there is ``B (1 - B)``, about 0, and ``1 -> 1`` is no
            increase. On rocket with the exact model the retrained barrier read above 0.5 at 90% of the
            imagined states (1 at steps 5 to 11 of every landing, which passes 1.7 to 2.8 m from Su), so
            every bound was 0; with ``wv = 0.1`` (and the lie weight 10 of the bound) it read at
            most 1e-4 there and c fell from 0.74 to 3e-6 per step. The term's gradient is B, so it
            does not fade where B saturates; the lie term still holds B up where the next step
            enters Su (its weight should stay well above ``wv``; ``tests/test_known_answer_bounds.py``
            checks that no certificate then exceeds the true safe probability).
        expectation (GaussianExpectation, optional): the rule; default quadrature.
        seed (int, optional): seed of the S0 / Su sampler.

    Example:
        >>> from sbrl.envs import SDEModelEnv, make
        >>> from sbrl.modules import DeterministicPolicy, NeuralSDE, SoftBarrier
        >>> real = make("sde2d")
        >>> model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None)
        >>> barrier = SoftBarrier.from_spec(real.safety_spec, hidden=16)
        >>> loss = BarrierLoss(barrier, model, DeterministicPolicy.from_env(real, hidden=8), seed=0)
        >>> out = loss(TensorDict({"observation": real.safety_spec.sample_state_space(64)}, [64]))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_initial', 'loss_lie', 'loss_unsafe', 'loss_visited']
        >>> loss.set_keys(observation="visited")
        >>> loss(TensorDict({}, []))
        Traceback (most recent call last):
        ...
        sbrl._validation.MissingKeyError: BarrierLoss needs the key 'visited' (observation) in its input, ...
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            observation (NestedKey): the visited states. Defaults to ``"observation"``.
            initial_observation (NestedKey): S0 samples (optional). Defaults to ``"initial_observation"``.
            unsafe_observation (NestedKey): Su samples (optional). Defaults to ``"unsafe_observation"``.
        """

        observation: NestedKey = "observation"
        initial_observation: NestedKey = "initial_observation"
        unsafe_observation: NestedKey = "unsafe_observation"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_initial", "loss_unsafe", "loss_lie", "loss_visited", "eta_hat", "unsafe_min", "lie_max", "lie_violation_rate", "lie_stderr", "lie_weight"]

    def __init__(
        self,
        barrier: SoftBarrier,
        model_env,
        policy,
        *,
        initial_weight: float = 1.0,
        unsafe_weight: float = 1.0,
        lie_weight: float = 1.0,
        lie_margin: float = 0.0,
        lie_tolerance: float = 1e-4,
        adaptive_lie_weight: bool = True,
        lie_weight_growth: float = 1.02,
        lie_weight_max: float = 1e4,
        num_initial: int = 256,
        num_unsafe: int = 256,
        unsafe_loss: str = "log",
        initial_loss: str = "linear",
        visited_unsafe: bool = False,
        visited_weight: float = 0.0,
        expectation: GaussianExpectation | None = None,
        seed: int | None = None,
    ):
        super().__init__()
        self._set_in_keys()
        if not isinstance(barrier, SoftBarrier):
            raise TypeError(f"barrier must be a sbrl.modules.SoftBarrier, got {type(barrier).__name__}.")
        self.barrier = barrier
        self.model_env = model_env
        self.policy = policy
        self.initial_weight = check_weight("initial_weight", initial_weight)
        self.unsafe_weight = check_weight("unsafe_weight", unsafe_weight)
        self.register_buffer("lie_weight", torch.tensor(check_weight("lie_weight", lie_weight)))
        self.lie_margin = check_weight("lie_margin", lie_margin)
        self.lie_tolerance = check_positive_float("lie_tolerance", lie_tolerance)
        self.adaptive_lie_weight = bool(adaptive_lie_weight)
        self.lie_weight_growth = check_positive_float("lie_weight_growth", lie_weight_growth)
        if self.lie_weight_growth < 1:
            raise ValueError(f"lie_weight_growth={lie_weight_growth!r} must be >= 1 (the weight is only raised).")
        self.lie_weight_max = check_positive_float("lie_weight_max", lie_weight_max)
        self.num_initial = check_positive_int("num_initial", num_initial)
        self.num_unsafe = check_positive_int("num_unsafe", num_unsafe)
        if unsafe_loss not in UNSAFE_LOSSES:
            raise ValueError(f"unsafe_loss={unsafe_loss!r} is not supported; choose one of {UNSAFE_LOSSES}.")
        self.unsafe_loss = unsafe_loss
        if initial_loss not in INITIAL_LOSSES:
            raise ValueError(f"initial_loss={initial_loss!r} is not supported; choose one of {INITIAL_LOSSES}.")
        self.initial_loss = initial_loss
        self.visited_unsafe = bool(visited_unsafe)
        self.visited_weight = check_weight("visited_weight", visited_weight)
        self.expectation = expectation if expectation is not None else GaussianExpectation()
        self.generator = torch.Generator(device=model_env.device)
        seed_generator(self.generator, seed)


    def _samples(self, tensordict: TensorDictBase, field: str) -> torch.Tensor:
        spec, d = self.model_env.safety_spec, self.barrier.state_dim
        given = self.get_states(tensordict, field, d, default=None)
        if given is not None:
            return given
        if field == "initial_observation":
            return spec.sample_initial(self.num_initial, self.generator)
        return spec.sample_unsafe(self.num_unsafe, self.generator)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        barrier = self.barrier
        visited = self.get_states(tensordict, "observation", barrier.state_dim)
        initial = self._samples(tensordict, "initial_observation")
        b_initial = barrier.value(initial)
        unsafe = self._samples(tensordict, "unsafe_observation")
        if self.visited_unsafe:
            unsafe = torch.cat((unsafe, visited[self.model_env.safety_spec.is_unsafe(visited)]))
        b_unsafe = barrier.value(unsafe)
        # The policy's action and the model's step are constants here: only the barrier learns.
        increase, stderr, outside = supermartingale_increase(
            barrier.value, self.model_env, self.policy, visited, self.expectation, through_step=False
        )
        lie_max = masked_max(increase.detach().squeeze(-1), outside)
        violations = (increase.detach().squeeze(-1) > self.lie_tolerance) & outside
        weight = self.lie_weight.clone()
        if self.adaptive_lie_weight and torch.is_grad_enabled() and bool(lie_max > self.lie_tolerance):
            self.lie_weight.mul_(self.lie_weight_growth).clamp_(max=self.lie_weight_max)
        return TensorDict(
            {
                "loss_initial": self.initial_weight * self._initial_term(b_initial, initial),
                "loss_unsafe": self.unsafe_weight * self._unsafe_term(b_unsafe),
                "loss_lie": weight * masked_mean(torch.relu(increase + self.lie_margin).squeeze(-1), outside),
                "loss_visited": self._visited_term(visited, outside),
                "eta_hat": b_initial.detach().max(),
                "unsafe_min": b_unsafe.detach().min(),
                "lie_max": lie_max,
                "lie_violation_rate": violations.float().sum() / outside.sum().clamp_min(1),
                "lie_stderr": masked_mean(stderr.detach().squeeze(-1), outside),
                "lie_weight": weight,
            },
            batch_size=[],
        )

    def _visited_term(self, visited: torch.Tensor, outside: torch.Tensor) -> torch.Tensor:
        if not self.visited_weight:
            return visited.new_zeros(())
        return self.visited_weight * masked_mean(self.barrier.neg_log_complement(visited).squeeze(-1), outside)

    def _initial_term(self, b_initial: torch.Tensor, initial: torch.Tensor) -> torch.Tensor:
        if self.initial_loss == "linear":
            return b_initial.mean()
        return self.barrier.neg_log_complement(initial).mean()

    def _unsafe_term(self, b_unsafe: torch.Tensor) -> torch.Tensor:
        if self.unsafe_loss == "linear":
            return (1 - b_unsafe).mean()
        return -torch.log(b_unsafe.clamp_min(1e-12)).mean()

    def increase(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(E[B(s') | s] - B(s), stderr, outside Su)`` at ``states`` without gradients (for evaluation)."""
        with torch.no_grad():
            return supermartingale_increase(self.barrier.value, self.model_env, self.policy, states, self.expectation)
