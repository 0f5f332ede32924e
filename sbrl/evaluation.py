"""The evaluation protocol of the paper's Table 1: safe rate, return and safety lower bounds.

* :func:`evaluate_policy`: s_e over N real trajectories (default 500, noise on, full horizon, start
  states from S0) with its 95% Clopper–Pearson interval, J (mean, std) and the first unsafe step of
  each unsafe trajectory.
* :func:`model_mismatch`: Delta, the per-coordinate largest gap between real and model rollouts of
  the policy from the same start states. The pairs are **noise-free** (both the real env and the
  model roll out their drift only): two independent noise paths would measure mostly the noise, not
  the model (on ``sde2d`` under a trained policy, Delta = (0.047, 0.345) with independent noise
  against (0.003, 0.011) noise-free). The stochasticity is accounted for by the barrier, which is
  trained on the model's noisy step.
* :func:`practical_lower_bound`: Su enlarged by Delta (:meth:`~sbrl.envs.SafetySpec.dilated`), a
  barrier retrained on it with the policy and the model frozen, then ``1 - max B(imagined) / lam_u``
  (the paper's practical bound, divided by lam_u = min B on the enlarged Su as Ville's inequality
  asks), Ville's bound ``1 - eta / lam_u`` (only where the measured supermartingale condition
  holds) and Kushner's finite-horizon c-martingale bound ``1 - (eta + c T) / lam_u``, each flagged
  valid when it is at most the measured s_e and vacuous where it carries no information.
* :class:`SafetyEvaluationHook`: the same evaluation as a TorchRL trainer hook;
  :class:`ModelMismatchHook`: Delta under the current policy, every iteration, as one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.trainers import TrainerHookBase

from sbrl._validation import check_positive_int
from sbrl.envs.safe_control_env import SafeControlEnv
from sbrl.modules.expectation import GaussianExpectation
from sbrl.objectives.barrier_loss import BarrierLoss
from sbrl.objectives.common import masked_max, supermartingale_increase
from sbrl.stats import clopper_pearson, unseen_probability
from sbrl.trainers.accounting import PhaseClock
from sbrl.trainers.barrier_phase import fit_barrier, imagined_states, visited_state_sampler


@dataclass
class SafetyEvaluation:
    """The real-env metrics of a policy (see :func:`evaluate_policy`)."""

    episodes: int
    safe: int
    safe_rate: float
    ci_low: float
    ci_high: float
    return_mean: float
    return_std: float
    first_unsafe_steps: list[int] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def check_evaluation_env(env) -> SafeControlEnv:
    """The :class:`SafeControlEnv` under ``env`` (itself, or the base of a ``TransformedEnv`` over one); ``TypeError`` otherwise."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, SafeControlEnv):
        raise TypeError(
            f"env must be a SafeControlEnv (see sbrl.envs.make) or a TransformedEnv over one, got {type(env).__name__}"
            + (f" over {type(base).__name__}" if base is not env else "") + "."
        )
    return base


def _evaluation_env(env, episodes: int, seed: int, process_noise: bool = True):
    """A fresh copy of ``env`` at ``episodes`` copies with its own seed; a ``TransformedEnv`` keeps a clone of its transforms."""
    base = check_evaluation_env(env)
    fresh = SafeControlEnv(base.system, batch_size=episodes, device=base.device, seed=seed, process_noise=process_noise)
    return TransformedEnv(fresh, env.transform.clone()) if isinstance(env, TransformedEnv) else fresh


@torch.no_grad()
def rollout_policy(env: SafeControlEnv, policy, episodes: int = 500, seed: int = 0, process_noise: bool = True, start=None):
    """``episodes`` full-horizon real trajectories of ``policy`` (deterministic mode) in a fresh copy of ``env``.

    ``start`` (``(episodes, d)``) fixes the initial states; by default they are drawn from S0.
    """
    episodes = check_positive_int("episodes", episodes)
    copy_env = _evaluation_env(env, episodes, seed, process_noise)
    td = copy_env.reset()
    if start is not None:
        td.set("observation", start.to(td.device))
        td = copy_env.reset(td, set_state=True)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return copy_env.rollout(check_evaluation_env(copy_env).horizon, policy, tensordict=td, auto_reset=False, break_when_any_done=False)


def evaluate_policy(env: SafeControlEnv, policy, episodes: int = 500, seed: int = 0) -> SafetyEvaluation:
    """s_e, its 95% Clopper–Pearson interval, J and the first unsafe steps over ``episodes`` real trajectories.

    A trajectory is safe when none of its reached states lies in Su (the start states lie in S0).

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> from sbrl.control import LinearFeedback
        >>> from sbrl.envs import make
        >>> policy = TensorDictModule(LinearFeedback([[0.5, 3.3]], [0.0, 0.0], [0.0], [-5.0], [5.0]), ["observation"], ["action"])
        >>> result = evaluate_policy(make("sde2d"), policy, episodes=100, seed=0)
        >>> result.safe_rate, round(result.ci_low, 3)
        (1.0, 0.964)
    """
    return summarize_rollout(rollout_policy(env, policy, episodes, seed))


def summarize_rollout(td) -> SafetyEvaluation:
    """The metrics of :func:`evaluate_policy` from real trajectories of :func:`rollout_policy`, shape ``(episodes, T)``."""
    if td.ndim != 2 or ("next", "cost") not in td.keys(True):
        raise ValueError(
            f"expected a rollout of shape (episodes, T) with ('next', 'cost'), as rollout_policy returns; got shape "
            f"{tuple(td.shape)} with keys {sorted(map(str, td.keys(True)))[:6]}."
        )
    episodes = td.shape[0]
    cost = td.get(("next", "cost")).squeeze(-1)                    # (episodes, T)
    unsafe = cost.amax(-1) > 0
    first = cost.argmax(-1)[unsafe] + 1
    safe = int((~unsafe).sum())
    low, high = clopper_pearson(safe, episodes)
    ret = td.get(("next", "reward")).sum(dim=(-2, -1))
    return SafetyEvaluation(
        episodes=episodes, safe=safe, safe_rate=safe / episodes, ci_low=low, ci_high=high,
        return_mean=float(ret.mean()), return_std=float(ret.std()) if episodes > 1 else 0.0,
        first_unsafe_steps=[int(t) for t in first],
    )


@torch.no_grad()
def model_mismatch(env: SafeControlEnv, model_env, policy, episodes: int = 100, seed: int = 0) -> torch.Tensor:
    """Delta per coordinate: ``max_{i, t} |s_real - s_model|`` over noise-free paired rollouts from the same S0 states.

    Both the real env and the model roll out without noise, from the same start states, under the
    policy's deterministic action (see the module docstring for why).
    """
    real = rollout_policy(env, policy, episodes, seed, process_noise=False)
    start = real.get("observation")[:, 0]
    quiet = model_env.with_safety_spec(model_env.safety_spec, seed=seed)
    quiet.process_noise = False
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        imagined = quiet.imagine(policy, start, env.horizon)
    gap = (real.get(("next", "observation")) - imagined.get(("next", "observation"))).abs()
    return gap.reshape(-1, gap.shape[-1]).amax(0)


def c_martingale_bound(eta: float, c: float, horizon: int, lam_u: float, unseen: float = 0.0) -> float:
    """Kushner's finite-horizon bound on the safe probability: ``1 - (eta + c T) / lam_u - unseen`` (clipped to [0, 1]).

    ``eta`` bounds B on S0, ``c >= 0`` the largest per-step increase of E[B] outside Su, ``lam_u``
    the smallest B on Su. ``unseen`` is the probability, where eta and c come from samples, that a
    run starts above eta or visits a state whose increase exceeds c (:attr:`SampledConditions.unseen`):
    stopping a run there, the bound holds for the rest with the measured numbers.

    Example:
        >>> c_martingale_bound(eta=0.01, c=1e-4, horizon=100, lam_u=0.99)
        0.9797979797979798
        >>> round(c_martingale_bound(eta=0.01, c=1e-4, horizon=100, lam_u=0.99, unseen=0.015), 4)
        0.9648
    """
    if not lam_u > 0:
        return 0.0
    return min(1.0, max(0.0, 1.0 - (eta + max(c, 0.0) * horizon) / lam_u - unseen))


BOUND_ASSUMPTIONS = {
    "practical": "the paper's practical bound 1 - max B over the imagined states: can exceed the truth (the known "
                 "answers); needs the real system run without noise (a simulator) for Delta",
    "ville": "needs B to be a supermartingale outside Su (reported only where the measured c T is within tolerance); "
             "less the unseen allowance",
    "c_martingale": "Kushner's finite-horizon bound with the measured largest increase c per step, less the unseen "
                    "allowance: the chance (at 95% confidence) that a run visits a state with a larger increase than "
                    "the sampled runs showed, or starts where B exceeds the sampled eta",
}


@dataclass
class PracticalBound:
    """The lower bounds of :func:`practical_lower_bound`, each with ``lam_u``, its validity against s_e and its condition.

    ``ville`` is ``None`` where its condition fails (``conditions["ville"]`` says why);
    ``vacuous[name]`` is the reason a bound carries no information (S0 meets the enlarged Su, max B
    reaches lam_u, the bound is 0), else ``None``; ``headline`` names the bound to report first (the
    c-martingale bound: sound under its stated assumptions, unlike the practical one),
    ``assumptions`` what each one assumes and ``synthesis`` how the barrier was made where it was
    not retrained (:func:`~sbrl.certificates.grid_lower_bound`).
    """

    delta: list[float]
    lam_u: float
    eta: float
    max_imagined: float
    c: float
    horizon: int
    practical: float
    ville: float | None
    c_martingale: float
    unseen: float = 0.0
    safe_rate: float | None = None
    valid: dict = field(default_factory=dict)
    conditions: dict = field(default_factory=dict)
    vacuous: dict = field(default_factory=dict)
    headline: str = "c_martingale"
    assumptions: dict = field(default_factory=lambda: dict(BOUND_ASSUMPTIONS))
    synthesis: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def headline_value(self) -> float:
        """The value of the bound named by ``headline`` (0 where that bound is withheld)."""
        value = getattr(self, self.headline)
        return 0.0 if value is None else float(value)


class SampledConditions(NamedTuple):
    """The barrier's conditions at sampled states (:func:`sampled_conditions`), the largest B over the imagined states and the generator after the S0 / Su draws.

    ``unseen`` is what the samples cannot see, at the given confidence: the probability that a fresh
    run visits a state whose increase exceeds ``c`` (``c`` is the largest over ``episodes`` runs),
    plus that of an S0 state with B above ``eta`` (the largest over ``samples`` draws); see
    :func:`~sbrl.stats.unseen_probability`.
    """

    lam_u: float
    eta: float
    c: float
    max_imagined: float
    generator: torch.Generator
    unseen: float


#: states per batch of the sampled conditions' imagined runs: bounds their memory, whatever ``episodes`` is
CONDITION_CHUNK_STATES = 32768


@torch.no_grad()
def sampled_conditions(barrier, model_env, policy, episodes: int, seed: int, expectation, samples: int = 8192,
                       confidence: float = 0.95) -> SampledConditions:
    """``lam_u`` (min B on ``samples`` Su samples), ``eta`` (max B on ``samples`` S0 samples) and ``c``.

    ``c`` is the largest increase of E[B] outside Su (at least 0) under ``model_env``'s step, at the
    states of ``episodes`` imagined rollouts of ``policy`` drawn with ``model_env``'s own generator,
    in batches of about :data:`CONDITION_CHUNK_STATES` states (so many runs fit in memory; the
    batches draw in turn from the generator); ``max_imagined`` is the largest B over those states.
    The S0 / Su samples come from a generator seeded with ``seed``, returned for further draws, and
    ``unseen`` is the allowance of :class:`SampledConditions` at ``confidence``. The bounds of
    :func:`practical_lower_bound` and :func:`sbrl.certificates.data_only_bound` read these numbers.
    """
    episodes, samples = check_positive_int("episodes", episodes), check_positive_int("samples", samples)
    spec = model_env.safety_spec
    generator = torch.Generator(device=model_env.device).manual_seed(seed)
    lam_u = float(barrier.value(spec.sample_unsafe(samples, generator)).min())
    eta = float(barrier.value(spec.sample_initial(samples, generator)).max())
    per_batch = max(1, CONDITION_CHUNK_STATES // (int(model_env.horizon) + 1))
    c, max_imagined = 0.0, 0.0
    for done in range(0, episodes, per_batch):
        states = imagined_states(model_env, policy, min(per_batch, episodes - done))
        increase, _, outside = supermartingale_increase(barrier.value, model_env, policy, states, expectation)
        c = max(c, float(masked_max(increase.squeeze(-1), outside)))
        max_imagined = max(max_imagined, float(barrier.value(states).max()))
    unseen = unseen_probability(episodes, confidence) + unseen_probability(samples, confidence)
    return SampledConditions(lam_u, eta, c, max_imagined, generator, unseen)


def enlarged_by_delta(env: SafeControlEnv, model_env, policy, seed: int = 0):
    """``(delta, enlarged)``: Delta of :func:`model_mismatch` and a copy of ``model_env`` (generator seeded ``seed``) whose Su is dilated by it."""
    delta = model_mismatch(env, model_env, policy, seed=seed)
    return delta, model_env.with_safety_spec(model_env.safety_spec.dilated(delta.cpu()), seed=seed)


def practical_lower_bound(
    env: SafeControlEnv,
    model_env,
    policy,
    barrier,
    steps: int = 1000,
    episodes: int = 200,
    batch_size: int = 1024,
    seed: int = 0,
    safe_rate: float | None = None,
    lr: float = 1e-3,
    loss_kwargs: dict | None = None,
    pin_unsafe: bool | None = None,
    state_space_share: float = 0.25,
    progress: bool = False,
    supermartingale_tolerance: float = 1e-3,
    lr_schedule: str = "cosine",
    samples: int = 8192,
) -> PracticalBound:
    """The paper's practical safety lower bound, with Ville's and the c-martingale bound beside it.

    Delta from noise-free pairs (:func:`model_mismatch`); Su dilated by Delta; a copy of ``barrier``
    retrained for ``steps`` on the enlarged set with the policy and the model frozen (imagined
    states of the policy plus states of S); then, over ``episodes`` fresh imagined rollouts and
    S0 / Su samples: ``lam_u`` (min B on the enlarged Su), ``eta`` (max B on S0), ``max_imagined``
    (max B over the imagined states) and ``c`` (the largest increase of E[B] outside the enlarged
    Su). ``valid`` says for each bound whether it is at most ``safe_rate`` (the measured s_e, when
    given): a bound above s_e is flagged, not hidden.

    With ``pin_unsafe=True`` the retrained copy is pinned to 1 on the enlarged Su (lam_u = 1 by
    construction, see :class:`~sbrl.modules.SoftBarrier`); ``None`` keeps ``barrier``'s own choice
    (pinned with a fixed lie weight is what ``sbrl-train`` uses: unpinned with the adaptive weight,
    the copy can collapse to B = 1 everywhere, a vacuous bound). ``state_space_share`` is the share
    of the retraining states drawn from S (the rest are imagined); ``lr_schedule`` that of the
    retraining (:func:`~sbrl.trainers.barrier_phase.fit_barrier`: ``"cosine"`` anneals it, so the
    barrier that is measured has settled). ``samples`` S0 and Su states give eta and lam_u; with
    ``episodes`` they set the ``unseen`` allowance (:class:`SampledConditions`).

    No number without its condition: Ville's bound ``1 - eta / lam_u`` is reported only where the
    measured ``c T`` is at most ``supermartingale_tolerance`` (else ``None``, with the reason in
    ``conditions``), and a bound is flagged ``vacuous`` where S0 meets the enlarged Su, max B over the
    imagined states reaches lam_u, or it is 0. Ville's and the c-martingale bound subtract ``unseen``
    (:class:`SampledConditions`, 95% confidence): their eta and c are maxima over samples, and a run
    can start or pass where no sample was (docs/certificates.md). The practical bound is the paper's
    and stays as it defines it; it can read above the truth, so ``headline`` is the c-martingale bound.
    """
    delta, enlarged = enlarged_by_delta(env, model_env, policy, seed)
    # a barrier pinned to 1 on Su is pinned on the enlarged Su instead
    pin = barrier.unsafe_set is not None if pin_unsafe is None else bool(pin_unsafe)
    retrained = barrier.pinned_to(enlarged.safety_spec.unsafe_set if pin else None)
    loss = BarrierLoss(retrained, enlarged, policy, seed=seed, **(loss_kwargs or {}))
    sampler = visited_state_sampler(enlarged, policy, batch_size, state_space_share=state_space_share)
    fit_barrier(loss, sampler, steps, lr=lr, progress=progress, lr_schedule=lr_schedule)
    return barrier_bounds(retrained, enlarged, policy, delta, episodes=episodes, seed=seed, expectation=loss.expectation,
                          safe_rate=safe_rate, supermartingale_tolerance=supermartingale_tolerance, samples=samples)


def barrier_bounds(
    barrier, model_env, policy, delta, episodes: int = 200, seed: int = 0, expectation=None, safe_rate: float | None = None,
    supermartingale_tolerance: float = 1e-3, headline: str = "c_martingale", synthesis: dict | None = None, samples: int = 8192,
) -> PracticalBound:
    """The bounds of a given barrier under ``model_env`` (Su already enlarged by ``delta``): what :func:`practical_lower_bound` reports after its retraining.

    ``lam_u``, ``eta``, ``c`` and ``unseen`` from :func:`sampled_conditions` over ``episodes`` fresh
    imagined rollouts (``expectation``'s rule for E[B(s') | s], default
    :class:`~sbrl.modules.expectation.GaussianExpectation`), ``max_imagined`` the largest B over their
    states; then the three bounds with their conditions, vacuity and validity against ``safe_rate``
    as documented there. ``headline`` names the bound to report first; ``synthesis`` is carried
    into the result (how the barrier was made).
    """
    if headline not in BOUND_ASSUMPTIONS:
        raise ValueError(f"headline={headline!r} is not a bound; choose one of {sorted(BOUND_ASSUMPTIONS)}.")
    expectation = expectation or GaussianExpectation()
    spec = model_env.safety_spec
    sampled = sampled_conditions(barrier, model_env, policy, episodes, seed, expectation, samples=samples)
    lam_u, eta, c, unseen = sampled.lam_u, sampled.eta, sampled.c, sampled.unseen
    max_imagined = sampled.max_imagined
    with torch.no_grad():
        s0_meets_unsafe = bool(spec.is_unsafe(spec.sample_initial(8192, sampled.generator)).any())
    horizon = int(model_env.horizon)
    conditions = {}
    ville = max(0.0, 1.0 - eta / lam_u - unseen)
    if c * horizon > supermartingale_tolerance:
        conditions["ville"] = (
            f"null: B is not a supermartingale outside Su at the measured states (c = {c:.3g} per step, "
            f"c T = {c * horizon:.3g} > tolerance {supermartingale_tolerance:.3g})"
        )
        ville = None
    bounds = dict(practical=max(0.0, 1.0 - max_imagined / lam_u), ville=ville, c_martingale=c_martingale_bound(eta, c, horizon, lam_u, unseen))
    vacuous = {}
    for name, value in bounds.items():
        if value is None:
            continue
        reason = None
        if s0_meets_unsafe:
            reason = "S0 meets Su enlarged by Delta"
        elif name == "practical" and max_imagined >= lam_u:
            reason = f"max B over the imagined states ({max_imagined:.3g}) reaches lam_u ({lam_u:.3g})"
        elif value == 0.0:
            reason = "the bound is 0"
        vacuous[name] = reason
    valid = {} if safe_rate is None else {k: bool(v <= safe_rate) for k, v in bounds.items() if v is not None}
    return PracticalBound(
        delta=[float(x) for x in delta], lam_u=lam_u, eta=eta, max_imagined=max_imagined, c=c, horizon=horizon, unseen=unseen,
        safe_rate=safe_rate, valid=valid, conditions=conditions, vacuous=vacuous, headline=headline,
        synthesis=dict(synthesis or {}), **bounds,
    )


class PeriodicMeasurementHook(TrainerHookBase):
    """A ``post_steps_log`` trainer hook that measures every ``interval``-th call and returns what it logs.

    Subclasses define :meth:`measure` (``seed`` is the hook's seed plus its call count, so every
    measurement draws fresh states and a resumed run draws what the uninterrupted one drew); the
    call count is the hook's ``state_dict``.
    """

    default_name = "measurement"
    phase = "evaluation"

    def __init__(self, interval: int, seed: int, prefix: str, clock=None):
        self.interval = check_positive_int("interval", interval)
        self.seed, self.prefix, self.count = int(seed), prefix, 0
        self.clock = PhaseClock() if clock is None else clock  # sums the measurement time under ``phase``

    def measure(self, seed: int) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, batch=None) -> dict | None:
        out = None
        if self.count % self.interval == 0:
            seed = self.seed + self.count
            out = self.clock.timed(self.phase, self.measure, seed)
        self.count += 1
        return out

    def register(self, trainer, name: str | None = None) -> None:
        trainer.register_module(name or self.default_name, self)
        trainer.register_op("post_steps_log", self)

    def state_dict(self) -> dict:
        return {"count": self.count}

    def load_state_dict(self, state_dict: dict) -> None:
        self.count = int(state_dict["count"])


class SafetyEvaluationHook(PeriodicMeasurementHook):
    """:func:`evaluate_policy` as a TorchRL trainer hook, logged through the trainer's logger.

    Registered at ``"post_steps_log"`` (like TorchRL's ``LogValidationReward``): every ``interval``-th
    call it evaluates the policy on ``episodes`` fresh real trajectories and returns
    ``{prefix}/safe_rate``, ``{prefix}/safe_rate_ci_low``, ``{prefix}/return_mean`` and
    ``{prefix}/return_std``, which the trainer logs. The last evaluation is kept in ``last``, all
    of them in ``history`` (carried by its ``state_dict``).

    TorchRL's ``Trainer`` sends a logged value to its logger only once ``log_interval`` frames have
    passed since the key was last written (10,000 by default): with smaller batches most of this
    hook's values stay in the trainer's history but miss the logger, so build the trainer with
    ``log_interval`` at most the frames per batch (``sbrl-train`` uses 0).

    Args:
        env (SafeControlEnv): the real env (copied at the evaluation batch size), or a
            ``TransformedEnv`` over one (its transforms are cloned onto the copy).
        policy: the policy to evaluate (deterministic mode).
        interval (int): evaluate every ``interval`` calls. Default 1.
        episodes (int): trajectories per evaluation. Default 500.
        seed (int): seed of the evaluation env; each evaluation adds its call count.
        prefix (str): log-name prefix. Default ``"eval"``.
    """

    default_name = "safety_evaluation"

    def __init__(self, env: SafeControlEnv, policy, interval: int = 1, episodes: int = 500, seed: int = 0, prefix: str = "eval", clock=None):
        check_evaluation_env(env)  # at construction, not after the first batch has been trained on
        super().__init__(interval, seed, prefix, clock)
        self.env = env
        self.policy = policy
        self.episodes = check_positive_int("episodes", episodes)
        self.last: SafetyEvaluation | None = None
        self.history: list[dict] = []  # every evaluation: the call (iteration) it was made at, s_e and J

    def measure(self, seed: int) -> dict:
        self.last = evaluate_policy(self.env, self.policy, self.episodes, seed=seed)
        self.history.append({"iteration": self.count, "safe_rate": float(self.last.safe_rate), "return_mean": float(self.last.return_mean)})
        return {
            f"{self.prefix}/safe_rate": self.last.safe_rate,
            f"{self.prefix}/safe_rate_ci_low": self.last.ci_low,
            f"{self.prefix}/return_mean": self.last.return_mean,
            f"{self.prefix}/return_std": self.last.return_std,
        }

    def state_dict(self) -> dict:
        return dict(super().state_dict(), history=[dict(h) for h in self.history])

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        self.history = [dict(h) for h in state_dict.get("history", [])]


class ImaginedEvaluationHook(PeriodicMeasurementHook):
    """s_e and J of the policy measured in the model: :func:`summarize_rollout` of imagined rollouts, as a trainer hook.

    Registered at ``"post_steps_log"``; every ``interval``-th call it rolls the policy out (deterministic
    mode, no gradients) from ``episodes`` S0 samples for the full horizon through the model env, with
    the model's noise drawn from the hook's seed, and returns ``{prefix}/safe_rate`` (the share of
    imagined runs that never enter Su) and ``{prefix}/return_mean``. It uses no real episode: it is
    what the ``imagined`` selection rule compares (:class:`~sbrl.trainers.selection.PolicySelection`).

    Args:
        model_env (SDEModelEnv): the model.
        policy: the policy.
        interval (int): measure every ``interval`` calls. Default 1.
        episodes (int): imagined runs per measurement. Default 500.
        seed (int): seed of the start states and the model's noise; each measurement adds its call count.
        prefix (str): log-name prefix. Default ``"imagined"``.

    Example:
        >>> from sbrl.control import reference_controller
        >>> from sbrl.envs import KnownModelEnv, make
        >>> hook = ImaginedEvaluationHook(KnownModelEnv.from_env(make("sde2d")), reference_controller(make("sde2d")), episodes=200)
        >>> out = hook()
        >>> out["imagined/safe_rate"], hook.last.episodes
        (1.0, 200)
    """

    default_name = "imagined_evaluation"

    def __init__(self, model_env, policy, interval: int = 1, episodes: int = 500, seed: int = 0, prefix: str = "imagined", clock=None):
        super().__init__(interval, seed, prefix, clock)
        self.model_env, self.policy = model_env, policy
        self.episodes = check_positive_int("episodes", episodes)
        self.last: SafetyEvaluation | None = None

    @torch.no_grad()
    def measure(self, seed: int) -> dict:
        model = self.model_env.with_safety_spec(self.model_env.safety_spec, seed=seed)
        start = model.safety_spec.sample_initial(self.episodes, model.rng)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            runs = model.imagine(self.policy, start, model.horizon)
        self.last = summarize_rollout(runs)
        return {f"{self.prefix}/safe_rate": self.last.safe_rate, f"{self.prefix}/return_mean": self.last.return_mean}


class ModelMismatchHook(PeriodicMeasurementHook):
    """Delta under the current policy (:func:`model_mismatch`) as a TorchRL trainer hook: how far the model is off where the policy goes.

    Registered at ``"post_steps_log"``; every ``interval``-th call it measures Delta from
    ``episodes`` noise-free paired rollouts and returns ``{prefix}/delta_<coordinate>`` for the
    coordinates that define Su (those the practical bound dilates). Like :func:`model_mismatch`, it
    needs the real system run without noise, which only a simulator allows.

    Args:
        env (SafeControlEnv): the real env.
        model_env: the model env.
        policy: the policy (deterministic mode).
        interval (int): measure every ``interval`` calls. Default 1.
        episodes (int): paired rollouts. Default 100.
        seed (int): seed of the start states; each measurement adds its call count.
        prefix (str): log-name prefix. Default ``"model"``.
    """

    default_name = "model_mismatch"
    phase = "diagnostics"

    def __init__(self, env, model_env, policy, interval: int = 1, episodes: int = 100, seed: int = 0, prefix: str = "model", clock=None):
        system = check_evaluation_env(env).system
        super().__init__(interval, seed, prefix, clock)
        self.env, self.model_env, self.policy = env, model_env, policy
        self.episodes = check_positive_int("episodes", episodes)
        self.dims = sorted(system.safety_spec.unsafe_set.dims)
        self.names = [system.state_names[d] for d in self.dims]

    def measure(self, seed: int) -> dict:
        delta = model_mismatch(self.env, self.model_env, self.policy, self.episodes, seed=seed)
        return {f"{self.prefix}/delta_{name}": float(delta[d]) for d, name in zip(self.dims, self.names)}
