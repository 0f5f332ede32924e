"""The guided phase: a trajectory planned through the model, tracked, and distilled into the policy (in imagination or on real runs)."""

from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass, field, replace
from typing import Optional

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from sbrl._validation import check_positive_float, check_positive_int
from sbrl.control.trajectory import PlannedTrajectory, TrajectoryTracker, hold_plan, noise_free_step, plan_trajectory
from sbrl.envs.safety_spec import NormReward
from sbrl.envs.sde_model_env import SDEModelEnv
from sbrl.trainers.common import DivergenceGuard, guarded_step

GUESSES = ("zero", "push", "policy", "previous")
DISTIL_ON = ("imagined", "real", "both")


@dataclass
class GuideConfig:
    """When and how the soft barrier's loop guides its policy by a planned trajectory (``algo.guide``).

    The guided phase (:func:`guide_policy`) plans the best noise-free trajectory of the model from
    the centre of S0 that keeps ``clearance`` outside Su, tracks it by time-varying LQR and
    distils the tracker into the policy on imagined runs with injected noise (DART). It finds what
    backpropagation from a random policy does not: on cartpole the swing that lets the pole fall
    away from Su before catching it. It spends no real step: the plan, the
    tracker and the distillation all run on the model.

    Args:
        iterations: the outer iterations (0 is the first, after the first model fit) that run the
            guided phase before the barrier phase; empty (the default): never.
        clearance: how far outside Su the plan stays, in the units of ``SafetySpec.unsafe_margin``.
        action_share: a second solve, from the first, bounds the plan's actions to this share of
            their range around its middle (1: no second solve), so that the tracker keeps authority.
        maxiter: SLSQP iterations of each solve.
        guess: the solver's start: ``"zero"`` (zero actions clipped to the bounds and their
            rollout); ``"push"`` (a push away from Su: every action at ``+push_share`` of its
            half-range above the middle for ``push_steps`` steps, then at ``-push_share`` for as many, then the
            middle, or the same with the signs swapped, whichever rollout through the model keeps
            further from Su); ``"policy"`` (the current policy's noise-free rollout through the model);
            ``"previous"`` (the last guided phase's plan, solved again at ``action_share`` only;
            ``"push"`` the first time). SLSQP finds a local optimum near its start.
        push_share, push_steps: the push of ``guess="push"``.
        bounded_states: the state coordinates the plan keeps inside S's box (``None``: all). The
            bounds shape the solver's path too.
        state_weights: the tracker's Q diagonal (``None``: 1 / half-width^2 of S's box).
        hold_within: where the plan settles within this share of S's half-widths (on every
            coordinate) of the model's equilibrium nearest its slowest step in its second half,
            the tracker holds that equilibrium from then on by the stationary LQR of the model there
            (:func:`~sbrl.control.trajectory.hold_plan`): a time-invariant law at the rest point,
            which a state-only policy can imitate, in place of the plan's own tail, which ends
            with the horizon (``None``, the default: the tracker follows the plan to its end).
        hold_start: with ``hold_within``, where the hold starts: ``"settled"`` (the default), at the
            first step of the settled stretch that ends at the settle point; ``"first"``, at the
            plan's first step near the equilibrium, so that a plan that reaches the rest point,
            leaves it and comes back is held from its first arrival.
        action_weights: the tracker's R diagonal (``None``: 1 / half-range^2 of the actions).
        label_noise: the perturbations' standard deviations, as shares of the action half-range,
            one set of ``episodes`` imagined runs each.
        episodes: imagined runs per perturbation.
        model_noise: the imagined runs of the distillation sample the model's diffusion (``True``) or
            follow its drift, spread by the perturbations alone (``False``): a model fitted on
            little data predicts a wide diffusion (its step error), which spreads the runs beyond
            the tracker's reach.
        smoothing: a norm reward (:class:`~sbrl.envs.NormReward`, ``-||z||``) is planned as
            ``-(sqrt(||z||^2 + smoothing^2) - smoothing)``, differentiable where the plan ends (z = 0);
            0: as it is (SLSQP's result then jumps with the start's last digits).
        fit_steps, fit_batch_size, fit_lr: the behaviour-cloning fit (Adam, the rate annealed to 0).
        dagger_rounds, dagger_fit_steps, dagger_fit_lr: after the fit, rounds of DAgger in the
            model's imagination: the fitted policy's own ``episodes`` runs from S0, each state
            labelled by the tracker at its step where the tracker is in its linear regime (its
            force before the clip within the bounds; further out its clipped force is no
            expert's), added to the labels, and the policy fitted again from where it is
            (``dagger_fit_steps`` steps from ``dagger_fit_lr``). A state-only policy imitates a
            time-varying tracker least well on the states it reaches itself. 0 (the default): none.
        policy_phase: a guided iteration also runs the loop's policy phase after it.
        distil_on: where the tracker's labelled states come from. ``"imagined"`` (the default):
            imagined runs through the model, as above, in the guided iteration itself.
            ``"real"``: the tracker itself, its actions perturbed by ``label_noise[j]``, collects
            the next ``len(label_noise)`` real batches in place of the policy (one share each;
            :class:`GuidedCollectionPolicy`, every step counted as real data), and the policy is
            fitted to its unperturbed actions at those batches' states after the last of them;
            the policy phase rests meanwhile. A model fitted on little data plans a tracker that
            works on the real system where the policy distilled in that model's imagination does
            not.
            ``"both"``: as ``"real"``, and at the fit the same tracker also labels ``episodes``
            imagined runs per share through the model as refitted by then, on the tracker's
            own real runs (the labels of both are fitted together).
        fit_gains: with ``distil_on="real"`` or ``"both"``, the tracker that labels the imagined
            runs and the DAgger rounds at the fit: ``"plan"`` (the default), the one that collected;
            ``"refitted"``, its gains solved again along the same plan through the model as
            refitted by then (the real labels stay those recorded, unless ``relabel_real``).
        relabel_real: with ``fit_gains="refitted"``, the real states are labelled again too, by
            the refitted tracker at the steps they were visited, so that the labels of both come
            from one tracker (``False``, the default: the collecting tracker's).
        imagined_runs: with ``distil_on="both"``, which of the tracker's imagined runs label states:
            ``"all"`` (the default) or ``"safe"``, those that stay out of Su. The tracker's real runs
            were safe where its imagined ones are not, so those are the model's errors.
        barrier_rests: with ``distil_on="real"`` or ``"both"``, the barrier phase rests, as the policy
            phase does, from the plan until the fit: it would otherwise train on the imagined runs of
            a policy about to be replaced, whose runs may enter Su and drive B to 1 everywhere. The
            fit's own iteration then trains it, from where it is, on the fitted policy. ``False``
            (the default): it trains every iteration.
        replans, replan_above: with ``distil_on="real"`` or ``"both"``, a tracked batch with more than
            ``replan_above`` of its episodes unsafe drops the labels of its plan and plans again,
            at that iteration, through the model just refitted on it (the tracker's own runs), at
            most ``replans`` times in the run (0, the default: never); the label schedule then
            starts again, and the run's last iteration fits the policy to the labels collected so
            far if the schedule has not ended.
    """

    iterations: list = field(default_factory=list)
    clearance: float = 0.0
    action_share: float = 1.0
    maxiter: int = 700
    guess: str = "push"
    push_share: float = 0.4
    push_steps: int = 8
    bounded_states: Optional[list] = None
    state_weights: Optional[list] = None
    action_weights: Optional[list] = None
    hold_within: Optional[float] = None
    hold_start: str = "settled"
    label_noise: list = field(default_factory=lambda: [0.0, 0.05, 0.1, 0.2])
    smoothing: float = 0.05
    model_noise: bool = True
    episodes: int = 2000
    fit_steps: int = 12_000
    fit_batch_size: int = 4096
    fit_lr: float = 1e-3
    dagger_rounds: int = 0
    dagger_fit_steps: int = 3000
    dagger_fit_lr: float = 3e-4
    policy_phase: bool = False
    distil_on: str = "imagined"
    fit_gains: str = "plan"
    imagined_runs: str = "all"
    relabel_real: bool = False
    barrier_rests: bool = False
    replans: int = 0
    replan_above: float = 0.1

    def __post_init__(self):
        if self.distil_on not in DISTIL_ON:
            raise ValueError(f"algo.guide.distil_on={self.distil_on!r} is unknown; choose one of {', '.join(DISTIL_ON)}.")
        if not all(isinstance(k, int) and k >= 0 for k in self.iterations):
            raise ValueError(f"algo.guide.iterations={list(self.iterations)!r} is invalid: expected outer iteration indices >= 0 (0: the first).")
        if not (isinstance(self.clearance, (int, float)) and self.clearance >= 0):
            raise ValueError(f"algo.guide.clearance={self.clearance!r} is invalid: expected a number >= 0.")
        if not (isinstance(self.action_share, (int, float)) and 0 < self.action_share <= 1):
            raise ValueError(f"algo.guide.action_share={self.action_share!r} is invalid: expected a number in (0, 1] (1: one solve).")
        if self.guess not in GUESSES:
            raise ValueError(f"algo.guide.guess={self.guess!r} is unknown; choose one of {', '.join(GUESSES)}.")
        if not self.label_noise or not all(isinstance(s, (int, float)) and s >= 0 for s in self.label_noise):
            raise ValueError(f"algo.guide.label_noise={list(self.label_noise)!r} is invalid: expected a non-empty list of shares >= 0.")
        if not (isinstance(self.smoothing, (int, float)) and self.smoothing >= 0):
            raise ValueError(f"algo.guide.smoothing={self.smoothing!r} is invalid: expected a number >= 0 (0: the reward as it is).")
        if not (isinstance(self.push_share, (int, float)) and 0 <= self.push_share <= 1):
            raise ValueError(f"algo.guide.push_share={self.push_share!r} is invalid: expected a share of the action half-range in [0, 1].")
        if self.bounded_states is not None and not all(isinstance(i, int) and i >= 0 for i in self.bounded_states):
            raise ValueError(f"algo.guide.bounded_states={list(self.bounded_states)!r} is invalid: expected state indices >= 0, or null (all).")
        if self.hold_within is not None:
            check_positive_float("algo.guide.hold_within", self.hold_within)
        if self.hold_start not in ("settled", "first"):
            raise ValueError(f"algo.guide.hold_start={self.hold_start!r} is unknown; choose settled or first.")
        if not (isinstance(self.replans, int) and self.replans >= 0):
            raise ValueError(f"algo.guide.replans={self.replans!r} is invalid: expected an integer >= 0 (0: never replan).")
        if self.replans and not self.tracks_real:
            raise ValueError(f"algo.guide.replans={self.replans} needs algo.guide.distil_on=real or both (a plan is judged by its tracker's "
                             "real batches); set replans=0 or distil_on=real.")
        if not (isinstance(self.replan_above, (int, float)) and 0 <= self.replan_above < 1):
            raise ValueError(f"algo.guide.replan_above={self.replan_above!r} is invalid: expected a share of a batch's episodes in [0, 1).")
        for name in ("maxiter", "push_steps", "episodes", "fit_steps", "fit_batch_size", "dagger_fit_steps"):
            check_positive_int(f"algo.guide.{name}", getattr(self, name))
        check_positive_float("algo.guide.fit_lr", self.fit_lr)
        check_positive_float("algo.guide.dagger_fit_lr", self.dagger_fit_lr)
        if self.imagined_runs not in ("all", "safe"):
            raise ValueError(f"algo.guide.imagined_runs={self.imagined_runs!r} is unknown; choose all or safe.")
        if self.fit_gains not in ("plan", "refitted"):
            raise ValueError(f"algo.guide.fit_gains={self.fit_gains!r} is unknown; choose plan or refitted.")
        if self.relabel_real and self.fit_gains != "refitted":
            raise ValueError("algo.guide.relabel_real=true labels the real states by the refitted tracker; it needs "
                             "algo.guide.fit_gains=refitted.")
        if self.barrier_rests and not self.tracks_real:
            raise ValueError("algo.guide.barrier_rests=true rests the barrier while the tracker collects real batches; it needs "
                             "algo.guide.distil_on=real or both.")
        if self.fit_gains == "refitted" and not self.tracks_real:
            raise ValueError("algo.guide.fit_gains=refitted needs algo.guide.distil_on=real or both (the model is refitted on the tracker's "
                             "real runs); set fit_gains=plan.")
        if not (isinstance(self.dagger_rounds, int) and self.dagger_rounds >= 0):
            raise ValueError(f"algo.guide.dagger_rounds={self.dagger_rounds!r} is invalid: expected an integer >= 0 (0: none).")

    @property
    def tracks_real(self) -> bool:
        """Whether the plan's tracker collects real batches (``distil_on`` ``"real"`` or ``"both"``)."""
        return self.distil_on != "imagined"


class _PerturbedTracker(nn.Module):
    """The tracker at the step it is called, its action perturbed by N(0, sigma^2) per coordinate; it records (state, label)."""

    def __init__(self, tracker: TrajectoryTracker, sigma: torch.Tensor, generator: torch.Generator):
        super().__init__()
        self.tracker, self.sigma, self.generator = tracker, sigma, generator
        self.states, self.labels = [], []

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        label = self.tracker(observation)
        self.states.append(observation)
        self.labels.append(label)
        noise = torch.randn(label.shape, generator=self.generator, device=label.device, dtype=label.dtype)
        return label + self.sigma * noise


@dataclass
class GuideResult:
    """What a guided phase did: its plan, its tracker and the distillation's numbers (``metrics``, logged as ``guide/*``)."""

    plan: PlannedTrajectory
    tracker: TrajectoryTracker
    metrics: dict


def _rollout(step, start: torch.Tensor, horizon: int, act, low: torch.Tensor, high: torch.Tensor):
    """The noise-free rollout ``(states (T + 1, d), actions (T, m))`` of ``act(t, state)`` clipped to the bounds."""
    states, actions = [start], []
    with torch.no_grad():
        for t in range(horizon):
            actions.append(torch.maximum(torch.minimum(act(t, states[-1]), high), low))
            states.append(step(states[-1].unsqueeze(0), actions[-1].unsqueeze(0)).squeeze(0))
    return torch.stack(states), torch.stack(actions)


def _guess(model_env: SDEModelEnv, step, start: torch.Tensor, policy, config: GuideConfig, previous, margin):
    if config.guess == "previous" and previous is not None:
        return previous
    low, high = model_env.action_low.double().cpu(), model_env.action_high.double().cpu()
    mid, half, T = (low + high) / 2, (high - low) / 2, model_env.horizon
    if config.guess == "policy":
        def act(t, state):
            return policy.module(state.to(model_env.device, torch.float32).unsqueeze(0)).squeeze(0).double().cpu()

        return _rollout(step, start, T, act, low, high)
    if config.guess == "zero":
        return _rollout(step, start, T, lambda t, state: torch.zeros_like(low), low, high)
    k, best, best_clearance = config.push_steps, None, -float("inf")
    for sign in (1.0, -1.0):
        def act(t, state, sign=sign):
            return mid + sign * config.push_share * half * (1.0 if t < k else -1.0 if t < 2 * k else 0.0)

        guess = _rollout(step, start, T, act, low, high)
        clearance = float((-margin(guess[0][1:])).nan_to_num(-float("inf")).min())
        if best is None or clearance > best_clearance:
            best, best_clearance = guess, clearance
    return best


def planner_reward(spec, smoothing: float):
    """The reward the planner maximises: ``spec.reward``, with a :class:`~sbrl.envs.NormReward` smoothed at 0 by ``smoothing``."""
    if smoothing == 0 or not isinstance(spec.reward_fn, NormReward):
        return spec.reward
    dims, eps = list(spec.reward_fn.dims), float(smoothing)

    def reward(states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return -(torch.sqrt((states[..., dims] ** 2).sum(-1) + eps**2) - eps)

    return reward


def _cpu_step(model_env: SDEModelEnv):
    """The model's noise-free step for the planner and the tracker, which work in float64 on the CPU (the model's float64 copy lives where the model does)."""
    step = noise_free_step(model_env)
    if model_env.device == torch.device("cpu"):
        return step
    return lambda s, a: step(s.to(model_env.device), a.to(model_env.device)).cpu()


def _tracker_weights(model_env: SDEModelEnv, config: GuideConfig) -> tuple[list, list]:
    """The tracker's Q and R diagonals: ``config``'s, or 1 / half-width^2 of S's box and of the action range."""
    spec = model_env.safety_spec
    box_low, box_high = (v.double().cpu() for v in spec.state_box())
    half_s, half_a = (box_high - box_low) / 2, (model_env.action_high - model_env.action_low).double().cpu() / 2
    q = [1.0 / float(h) ** 2 for h in half_s] if config.state_weights is None else list(config.state_weights)
    r = [1.0 / float(h) ** 2 for h in half_a] if config.action_weights is None else list(config.action_weights)
    if len(q) != spec.state_dim or len(r) != half_a.numel():
        raise ValueError(
            f"algo.guide.state_weights={q} and action_weights={r} must have {spec.state_dim} and {half_a.numel()} entries "
            "(one per state and action coordinate), or be null."
        )
    return q, r


def track_plan(model_env: SDEModelEnv, config: GuideConfig, states: torch.Tensor, actions: torch.Tensor, step=None) -> TrajectoryTracker:
    """The time-varying LQR tracker of the plan ``(states (T + 1, d), actions (T, m))`` on the model's noise-free step as it is now.

    With ``config.hold_within`` the plan's settled tail is held at the model's equilibrium
    (:func:`~sbrl.control.trajectory.hold_plan`). ``step``: the model's noise-free step, if taken already.

    Example:
        >>> from sbrl.envs import KnownModelEnv, make
        >>> known = KnownModelEnv.from_env(make("sde2d"), batch_size=None, seed=0)
        >>> config = GuideConfig(clearance=0.3, maxiter=20)
        >>> plan, tracker = plan_through_model(known, config)
        >>> bool(torch.allclose(track_plan(known, config, plan.states, plan.actions).gains, tracker.gains))
        True
    """
    step = _cpu_step(model_env) if step is None else step
    low, high = model_env.action_low.double().cpu(), model_env.action_high.double().cpu()
    hold_from = None
    if config.hold_within is not None:
        box_low, box_high = (v.double().cpu() for v in model_env.safety_spec.state_box())
        states, actions, hold_from = hold_plan(step, states, actions, config.hold_within, (box_high - box_low) / 2, low, high,
                                                   first=config.hold_start == "first")
    return TrajectoryTracker(step, states, actions, *_tracker_weights(model_env, config), low, high, hold_from=hold_from)


def plan_through_model(model_env: SDEModelEnv, config: GuideConfig, policy=None, previous: tuple | None = None):
    """The guided phase's plan and tracker: :func:`~sbrl.control.plan_trajectory` on the model's noise-free step.

    The plan starts at the centre of S0's sampling box, keeps S's box (on ``config.bounded_states``) and
    ``config.clearance`` outside Su, and maximises the return, from ``config.guess`` (``previous``
    is the last plan's ``(states, actions)``); ``(plan, tracker)``, the tracker a
    :class:`~sbrl.control.trajectory.TrajectoryTracker` on the same step (its plan in float32, on the CPU).
    """
    spec = model_env.safety_spec
    step = _cpu_step(model_env)
    low_0, high_0 = spec.initial_set.sampling_box()
    start = ((low_0 + high_0) / 2).double().cpu()
    low, high = model_env.action_low.double().cpu(), model_env.action_high.double().cpu()
    box_low, box_high = (v.double().cpu() for v in spec.state_box())
    if config.bounded_states is not None and any(i >= spec.state_dim for i in config.bounded_states):
        raise ValueError(f"algo.guide.bounded_states={list(config.bounded_states)} names a coordinate beyond the state's {spec.state_dim}; "
                         f"give indices 0..{spec.state_dim - 1}, or null (all).")
    free = torch.ones(spec.state_dim, dtype=torch.bool)
    free[list(range(spec.state_dim)) if config.bounded_states is None else list(config.bounded_states)] = False
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    state_low, state_high = box_low.where(~free, -inf), box_high.where(~free, inf)
    spec64 = copy.deepcopy(spec).cpu().double()
    reward, plan = planner_reward(spec64, config.smoothing), None
    guess = _guess(model_env, step, start, policy, config, previous, spec64.unsafe_margin)
    replan = config.guess == "previous" and previous is not None  # the last plan already keeps the second solve's bounds
    shares = (config.action_share,) if replan or config.action_share == 1 else (1.0, config.action_share)
    for share in shares:
        mid, half = (low + high) / 2, (high - low) / 2
        plan = plan_trajectory(step, start, model_env.horizon, reward, mid - share * half, mid + share * half,
                               state_low=state_low, state_high=state_high, unsafe_margin=spec64.unsafe_margin,
                               clearance=config.clearance, guess=guess, maxiter=config.maxiter)
        guess = (plan.states, plan.actions)
    with torch.no_grad():  # the plan's own return under the true reward
        plan.total_reward = float(spec64.reward(plan.states[:-1], plan.actions).sum())
    return plan, track_plan(model_env, config, plan.states, plan.actions, step)


def guide_policy(model_env: SDEModelEnv, policy, config: GuideConfig, previous: tuple | None = None,
                 generator: torch.Generator | None = None, explode_factor: float = 1e3) -> GuideResult:
    """Plan through the model, track the plan, and fit ``policy`` to the tracker on imagined runs with injected noise.

    1. :func:`plan_through_model`: the plan and its tracker (``previous``: the last plan's
       ``(states, actions)``, the start of ``config.guess="previous"``).
    2. For each ``sigma`` of ``config.label_noise`` (a share of the action half-range), the tracker
       drives ``config.episodes`` imagined runs from S0 through ``model_env`` (its noise, the
       actions clipped), its actions perturbed by N(0, (sigma * half-range)^2); every visited state
       is labelled with the tracker's unperturbed action at that step (DART: the perturbations
       spread the states around the tracker's tube while each label keeps the step index the tracker used).
    3. ``policy`` (a :class:`~sbrl.modules.DeterministicPolicy`) is fitted to the labels by mean
       squared error, ``config.fit_steps`` Adam steps of ``config.fit_batch_size`` states, the rate
       annealed from ``config.fit_lr`` to 0 (cosine), guarded against divergence.
    4. The fitted policy alone on ``config.episodes`` imagined runs from S0: its imagined safe rate and return.

    The model env's ``rng`` draws the start states and the model's noise, ``generator`` (default
    the global one) the perturbations and the fit's batches. Returns a :class:`GuideResult`;
    ``metrics`` holds ``plan_return``, ``plan_defect``, ``plan_clearance``, ``plan_iterations``,
    ``tracker_safe_rate`` (the unperturbed tracker's imagined safe rate), ``fit_mse`` (the last batch's, in squared action
    half-ranges), ``imagined_safe_rate``, ``imagined_return`` and ``seconds``.

    Example:
        >>> from sbrl.envs import KnownModelEnv, make
        >>> from sbrl.modules import DeterministicPolicy
        >>> real = make("sde2d")
        >>> known = KnownModelEnv.from_env(real, batch_size=None, seed=0)
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> policy = DeterministicPolicy.from_env(real, hidden=32)
        >>> config = GuideConfig(clearance=0.3, maxiter=20, episodes=50, label_noise=[0.0, 0.1], fit_steps=1500, fit_batch_size=512)
        >>> result = guide_policy(known, policy, config, generator=torch.Generator().manual_seed(0))
        >>> result.plan.min_clearance >= 0.3 - 1e-6, result.metrics["tracker_safe_rate"], result.metrics["imagined_safe_rate"] > 0.9
        (True, 1.0, True)
    """
    if not isinstance(model_env, SDEModelEnv):
        raise TypeError(f"model_env must be an SDEModelEnv (or KnownModelEnv), got {type(model_env).__name__}.")
    if not isinstance(config, GuideConfig):
        raise TypeError(f"config must be a GuideConfig, got {type(config).__name__}.")
    clock = time.perf_counter()
    plan, tracker = plan_through_model(model_env, config, policy, previous)
    states, labels, tracker_safe = imagined_labels(model_env, tracker, config, generator)
    metrics = dict(_plan_numbers(plan, tracker), tracker_safe_rate=tracker_safe)
    metrics.update(imitate_tracker(model_env, policy, tracker, states, labels, config, generator, explode_factor))
    metrics["seconds"] = time.perf_counter() - clock
    return GuideResult(plan, tracker, metrics)


def imagined_labels(model_env: SDEModelEnv, tracker: TrajectoryTracker, config: GuideConfig,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, float]:
    """DART in imagination: ``(states, labels, tracker_safe_rate)`` of ``tracker`` on ``config.episodes`` imagined runs per label-noise share.

    For each ``sigma`` of ``config.label_noise`` (a share of the action half-range) the tracker
    drives the runs from S0 through ``model_env`` (its noise where ``config.model_noise``), its
    actions perturbed by N(0, (sigma * half-range)^2); every visited state is labelled with the
    tracker's unperturbed action at that step; with ``config.imagined_runs="safe"`` only the runs
    that stay out of Su are kept. ``tracker_safe_rate`` is the imagined safe share of the
    unperturbed runs (NaN without a share of 0).
    """
    spec, T = model_env.safety_spec, model_env.horizon
    tracker = tracker.to(model_env.device)
    half = (model_env.action_high - model_env.action_low) / 2
    states, labels, tracker_safe = [], [], []
    with _model_noise(model_env, config.model_noise), torch.no_grad():
        for sigma in config.label_noise:
            actor = _PerturbedTracker(tracker, float(sigma) * half, generator)
            tracker.restart()
            traj = model_env.imagine(TensorDictModule(actor, ["observation"], ["action"]), spec.sample_initial(config.episodes, model_env.rng), T)
            kept = slice(None) if config.imagined_runs == "all" else traj.get(("next", "cost")).squeeze(-1).amax(-1) == 0
            step_states, step_labels = torch.stack(actor.states)[:, kept], torch.stack(actor.labels)[:, kept]   # (T, runs, .), step by step
            states.append(step_states.reshape(-1, step_states.shape[-1])), labels.append(step_labels.reshape(-1, step_labels.shape[-1]))
            if sigma == 0:
                tracker_safe.append(_safe_share(traj))
    return torch.cat(states), torch.cat(labels), tracker_safe[0] if tracker_safe else float("nan")


@contextlib.contextmanager
def _model_noise(model_env: SDEModelEnv, on: bool):
    """Within the block the model env samples its diffusion only where ``on`` and it did before; restored after."""
    noise, model_env.process_noise = model_env.process_noise, model_env.process_noise and on
    try:
        yield
    finally:
        model_env.process_noise = noise


def _plan_numbers(plan: PlannedTrajectory, tracker: TrajectoryTracker) -> dict:
    return {"plan_return": plan.total_reward, "plan_defect": plan.max_defect, "plan_clearance": plan.min_clearance,
            "plan_iterations": plan.iterations, "hold_from": -1 if tracker.hold_from is None else tracker.hold_from}


def _safe_share(traj) -> float:
    return float((traj.get(("next", "cost")).squeeze(-1).amax(-1) == 0).float().mean())


def plan_metrics(model_env: SDEModelEnv, plan: PlannedTrajectory, tracker: TrajectoryTracker, episodes: int) -> dict:
    """The plan's numbers and the unperturbed tracker's safe share on ``episodes`` noise-free imagined runs from S0."""
    tracker.restart()
    with _model_noise(model_env, False), torch.no_grad():
        traj = model_env.imagine(TensorDictModule(tracker, ["observation"], ["action"]),
                                 model_env.safety_spec.sample_initial(episodes, model_env.rng), model_env.horizon)
    return dict(_plan_numbers(plan, tracker), tracker_safe_rate=_safe_share(traj))


def distil_policy(model_env: SDEModelEnv, policy, states: torch.Tensor, labels: torch.Tensor, config: GuideConfig,
                  generator: torch.Generator | None = None, explode_factor: float = 1e3) -> dict:
    """Fit ``policy`` to the tracker's ``labels`` at ``states`` by mean squared error; its numbers on the model.

    ``config.fit_steps`` Adam steps of ``config.fit_batch_size`` states (drawn by ``generator``), the
    rate annealed from ``config.fit_lr`` to 0 (cosine), guarded against divergence; rows with a
    non-finite state or label are dropped. Returns ``fit_mse`` (the last batch's, in squared action
    half-ranges), ``labelled_states``, and the fitted policy's ``imagined_safe_rate`` and
    ``imagined_return`` on ``config.episodes`` imagined runs from S0 (the model's noise as the loop has it).
    """
    if states.ndim != 2 or labels.ndim != 2 or states.shape[0] != labels.shape[0]:
        raise ValueError(f"states {tuple(states.shape)} and labels {tuple(labels.shape)} must be (n, state_dim) and (n, action_dim).")
    finite = torch.isfinite(states).all(-1) & torch.isfinite(labels).all(-1)
    states, labels = states[finite], labels[finite]
    if states.shape[0] == 0:
        raise ValueError("no finite labelled state to fit the policy to; the tracker's runs diverged (lower algo.guide.label_noise).")
    half = (model_env.action_high - model_env.action_low) / 2
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.fit_lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.fit_steps)
    guard = DivergenceGuard("guided fit", "lower algo.guide.fit_lr", explode_factor)
    scale = (half ** 2).mean()
    loss = torch.tensor(float("nan"))
    for k in range(config.fit_steps):
        batch = torch.randint(0, states.shape[0], (config.fit_batch_size,), generator=generator, device="cpu").to(states.device)
        loss = ((policy.module(states[batch]) - labels[batch]) ** 2).mean() / scale
        guarded_step(optimizer, loss, guard, k)
        schedule.step()
    with torch.no_grad():
        traj = model_env.imagine(policy, model_env.safety_spec.sample_initial(config.episodes, model_env.rng), model_env.horizon)
    return {"fit_mse": float(loss.detach()), "labelled_states": int(states.shape[0]), "imagined_safe_rate": _safe_share(traj),
            "imagined_return": float(traj.get(("next", "reward")).sum(-2).mean())}


def imitate_tracker(model_env: SDEModelEnv, policy, tracker: TrajectoryTracker, states: torch.Tensor, labels: torch.Tensor,
                    config: GuideConfig, generator: torch.Generator | None = None, explode_factor: float = 1e3) -> dict:
    """:func:`distil_policy` on the tracker's ``labels`` at ``states``, then ``config.dagger_rounds`` rounds of DAgger in imagination.

    Each round imagines the policy's own ``config.episodes`` runs from S0 through ``model_env`` (its
    noise where ``config.model_noise``), labels every state at its step with ``tracker`` where the
    tracker's force before the clip is within its bounds, adds them to the labels and fits the
    policy again, warm, for ``config.dagger_fit_steps`` steps from ``config.dagger_fit_lr``.
    Returns the last fit's numbers and, with rounds, ``dagger_kept_share`` (the last round's share of labelled states).
    """
    out = distil_policy(model_env, policy, states, labels, config, generator, explode_factor)
    again = replace(config, fit_steps=config.dagger_fit_steps, fit_lr=config.dagger_fit_lr)
    tracker = tracker.to(model_env.device)
    for _ in range(config.dagger_rounds):
        with _model_noise(model_env, config.model_noise), torch.no_grad():
            traj = model_env.imagine(policy, model_env.safety_spec.sample_initial(config.episodes, model_env.rng), model_env.horizon)
        visited = traj.get("observation")
        steps = torch.arange(visited.shape[1], device=visited.device).expand(visited.shape[0], -1).reshape(-1)
        visited = visited.reshape(-1, visited.shape[-1])
        with torch.no_grad():
            raw = tracker.unclamped(steps, visited)
        linear = ((raw >= tracker.low) & (raw <= tracker.high)).all(-1) & torch.isfinite(visited).all(-1)
        states, labels = torch.cat([states, visited[linear]]), torch.cat([labels, raw[linear]])
        out = distil_policy(model_env, policy, states, labels, again, generator, explode_factor)
        out["dagger_kept_share"] = float(linear.float().mean())
    return out


class GuidedCollectionPolicy(TensorDictModuleBase):
    """The real collector's policy: ``policy``, or while armed a plan's tracker with perturbed actions (DART on real runs).

    Armed (:meth:`arm`), it acts as ``tracker`` at each env's ``step_count``, its action perturbed
    by N(0, sigma^2) per coordinate (torch's global generator, which the collector reseeds per
    batch) and clipped to the tracker's bounds, and it records every (observation, unperturbed
    action, step) triple; :meth:`take` returns and clears them. Disarmed, it is ``policy``. The guided phase
    with ``algo.guide.distil_on="real"`` (or ``"both"``) arms it for the batches after a plan.

    Args:
        policy: the collector's policy otherwise (a TensorDict module writing ``"action"``).

    Example:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, TensorDictModuleBase
        >>> zero = TensorDictModule(lambda o: torch.zeros(o.shape[0], 1), ["observation"], ["action"])
        >>> collect = GuidedCollectionPolicy(zero)
        >>> tracker = TrajectoryTracker(lambda s, a: s + 0.1 * a, torch.zeros(3, 1), torch.ones(2, 1), [1.0], [0.1], [-2.0], [2.0])
        >>> collect.arm(tracker, sigma=0.0)
        >>> td = collect(TensorDict({"observation": torch.zeros(4, 1), "step_count": torch.zeros(4, 1, dtype=torch.long)}, [4]))
        >>> td["action"].squeeze(-1).tolist(), collect.take()[1].shape
        ([1.0, 1.0, 1.0, 1.0], torch.Size([4, 1]))
        >>> collect.disarm(); float(collect(td)["action"].abs().sum())
        0.0
    """

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.in_keys = list(dict.fromkeys([*policy.in_keys, "step_count"]))
        self.out_keys = list(policy.out_keys)
        self.tracker, self.sigma = None, 0.0
        self._states, self._labels, self._steps = [], [], []

    @property
    def armed(self) -> bool:
        return self.tracker is not None

    def arm(self, tracker: TrajectoryTracker, sigma) -> None:
        """Act as ``tracker`` with its actions perturbed by N(0, sigma^2) (``sigma`` a number or one per action coordinate)."""
        if not isinstance(tracker, TrajectoryTracker):
            raise TypeError(f"tracker must be a TrajectoryTracker, got {type(tracker).__name__}.")
        self.tracker, self.sigma = tracker, sigma

    def disarm(self) -> None:
        """Act as the wrapped policy again."""
        self.tracker = None

    def take(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The (observation, unperturbed tracker action, step) triples recorded since the last call, as ``(n, d)``, ``(n, m)`` and ``(n,)``; clears them."""
        if not self._states:
            raise RuntimeError("no labelled state was recorded: arm() the policy and collect a batch first.")
        states, labels, steps = torch.cat(self._states), torch.cat(self._labels), torch.cat(self._steps)
        self._states, self._labels, self._steps = [], [], []
        return states, labels, steps

    def forward(self, tensordict):
        if self.tracker is None:
            return self.policy(tensordict)
        observation = tensordict.get("observation")
        steps = tensordict.get("step_count").reshape(observation.shape[:-1])
        tracker = self.tracker.to(observation.device)
        label = tracker.act(steps, observation)
        sigma = torch.as_tensor(self.sigma, dtype=label.dtype, device=label.device)
        action = (label + sigma * torch.randn(label.shape, dtype=label.dtype, device=label.device)).clamp(tracker.low, tracker.high)
        self._states.append(observation.reshape(-1, observation.shape[-1]).detach().clone())
        self._labels.append(label.reshape(-1, label.shape[-1]).detach().clone())
        self._steps.append(steps.reshape(-1).detach().clone())
        tensordict.set("action", action)
        return tensordict
