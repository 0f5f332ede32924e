"""The optimisation of one outer iteration of Algorithm 1, as a TorchRL ``OptimizationStepper``."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass
from typing import Optional

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.trainers import OptimizationStepper

from sbrl._validation import check_fraction, check_positive_float, check_positive_int
from sbrl.control.trajectory import TrajectoryTracker
from sbrl.envs.sets import Box
from sbrl.envs.system import ControlSystem
from sbrl.objectives.barrier_loss import BarrierLoss
from sbrl.objectives.common import policy_action
from sbrl.objectives.policy_loss import SoftBarrierPolicyLoss
from sbrl.objectives.sde_model_loss import SDEModelLoss, mixture_nll
from sbrl.objectives.value_loss import ImaginedValueLoss
from sbrl.stats import clustered_mean_stderr
from sbrl.trainers.accounting import PhaseClock, unsafe_episodes
from sbrl.trainers.barrier_phase import fit_barrier, imagined_states, visited_state_sampler
from sbrl.trainers.common import SeedStream, derived_seed, weights_loaded
from sbrl.trainers.guide_phase import (
    GuideConfig, GuidedCollectionPolicy, guide_policy, imagined_labels, imitate_tracker, plan_metrics, plan_through_model, track_plan,
)
from sbrl.trainers.model_phase import fit_model, inside_mask, model_region
from sbrl.trainers.policy_phase import action_change, fit_policy, shrink_update


@dataclass
class PhaseSizes:
    """How much each phase of an outer iteration does: the schema and defaults of ``algo.loop``.

    The defaults are those of ``sde2d``; ``conf/tuning/soft_barrier_<system>.yaml`` holds what
    differs on another system.

    Args:
        model_steps: gradient steps of the model's likelihood per iteration (K_model).
        model_batch_size: replayed transitions per model step.
        model_lr: Adam learning rate of the model.
        model_lr_decay: exponential decay of the model's learning rate per step (1: none).
        model_lr_restart: the decay starts again from ``model_lr`` at every iteration (``True``), so
            the model keeps learning as the policy reaches new states; ``False``: one decay over the
            whole run.
        model_data: ``"state_space"``: transitions that leave the model's region are dropped from
            its data (the rule of :func:`~sbrl.trainers.model_phase.fit_model`) and its state input
            is clamped to the region; ``"all"``: every transition, no clamp.
        model_region_margin: the region is S's box enlarged by this many half-widths on every side
            (:func:`~sbrl.trainers.model_phase.model_region`; 0: S's box).
        model_normalization: ``"data"``: the model's inputs are normalised by the first data it is
            fitted on (inside S with ``model_data="state_space"``); ``"state_space"``: by the box of
            S and the action bounds. On the reference controllers' data the first fits markedly
            better (``benchmarks/model_quality.py``) when the networks must learn r_dot = v; with
            the kinematics prior (``algo.networks.model_kinematics``) the second keeps a first batch of
            narrow spread from fixing a clamp box that the later policies leave. ``"data_each_iteration"``: as ``"data"``, and
            the state input's normalisation is refitted on all the replayed states (inside the
            model's region) before every later fit (``fit_model``'s ``refit_state_input``), the weights re-parametrised so that the
            model's function is unchanged (:meth:`~sbrl.modules.NeuralSDE.refit_state_normalization`):
            states beyond ``input_clip`` standard deviations of the first data are then no longer
            clamped.
        model_heldout_share: share of the replayed transitions held out of the model's fit for
            early stopping (:func:`~sbrl.trainers.model_phase.fit_model`; 0: none, every step runs).
        model_nll_beta: the model loss's beta-NLL power (:class:`~sbrl.objectives.SDEModelLoss`'s
            ``beta``; 0, the default: the plain NLL).
        model_patience: held-out measurements (every 25 steps) without improvement before the fit stops.
        model_recent_share: share of every model batch drawn from the newest real batch (the one the
            policy just collected; ``fit_model``'s recency), the rest uniformly from the buffer; 0:
            uniform.
        model_average_decay: the decay of the moving average of the model's parameters over each
            fit, which the fit ends on (:func:`~sbrl.trainers.model_phase.fit_model`'s
            ``average_decay``; 0, the default: the last step's weights).
        model_member_sampling: ``"trajectory"`` or ``"step"``: how imagined rollouts draw an
            ensemble member (``algo.networks.model_members`` > 1; :class:`~sbrl.envs.SDEModelEnv`).
        model_pessimistic: the barrier's expectation takes the worst member (ensembles only).
        barrier_steps: barrier steps per iteration (K_barrier).
        barrier_batch_size: visited states per barrier step.
        barrier_lr: Adam learning rate of the barrier.
        state_space_share: share of the barrier's visited states drawn uniformly from S.
        replay_share: share drawn from the real states in the replay buffer.
        imagined_episodes: imagined rollouts in the barrier's pool of visited states.
        policy_steps: policy steps per iteration (K_policy).
        policy_batch_size: imagined rollouts (start states from S0) per policy step.
        policy_lr: Adam learning rate of the policy.
        policy_grad_clip: largest gradient norm of a policy step.
        policy_max_action_change: a trust region on the policy phase (0, the default: none): after
            the phase, the update is shrunk until the policy's action at the newest real batch's
            states (inside the model's region) changes by at most this root mean square, in action
            half-ranges (:func:`~sbrl.trainers.policy_phase.shrink_update` on
            :func:`~sbrl.trainers.policy_phase.action_change`). The change is
            logged either way (``policy/action_change``, and ``policy/step_scale`` with the region).
        policy_max_disagreement_rise: a trust region in the model's own terms (``None``, the
            default: none; ensembles only): after the phase, the update is shrunk until the
            members' disagreement along the updated policy's imagined runs (``model/disagreement``'s
            measure, 64 runs from S0) is at most ``1 +`` this times the policy's before the update,
            both read with the same start states, members and noise; 0: no rise at all. The policy
            then moves only where the model is as sure as where it was
            (:func:`~sbrl.trainers.policy_phase.shrink_update`; logged as
            ``policy/disagreement_before``, ``policy/disagreement_after`` and ``policy/step_scale``).
        policy_bootstrap: ``False`` (default): each policy step rolls out ``algo.policy.horizon``
            steps (the full horizon by default) from S0 and sums the rewards. ``True``: the
            bootstrapped phase: short rollouts of ``algo.policy.horizon`` steps whose return is
            completed by a learned value (TD(lambda), ``algo.policy.lmbda``, ``gamma < 1``), trained
            by :class:`~sbrl.objectives.ImaginedValueLoss` after every policy step; the start states
            mix S0, replayed real states and imagined states (the two shares below).
        policy_initial_share: share of the policy's start states drawn from S0 (1 without bootstrap).
        policy_replay_share: share drawn from the real states in the replay buffer; the rest are
            imagined states of the current policy (rollouts from S0 through the model).
        model_linear_least_squares: before and after every fit, the model's linear path is set to
            the least-squares fit of the replayed transitions given its drift network
            (:func:`~sbrl.trainers.model_phase.fit_model`'s ``linear_least_squares``); ``False``,
            the default: gradient steps alone.
        value_lr: Adam learning rate of the value (bootstrapped phase only).
    """

    model_steps: int = 200
    model_batch_size: int = 512
    model_lr: float = 1e-3
    model_lr_decay: float = 0.997
    model_lr_restart: bool = True
    model_data: str = "state_space"
    model_region_margin: float = 1.0
    model_normalization: str = "data"
    model_heldout_share: float = 0.0
    model_patience: int = 4
    model_recent_share: float = 0.0
    model_nll_beta: float = 0.0
    model_average_decay: float = 0.0
    model_linear_least_squares: bool = False
    model_member_sampling: str = "trajectory"
    model_pessimistic: bool = False
    barrier_steps: int = 200
    barrier_batch_size: int = 512
    barrier_lr: float = 1e-3
    state_space_share: float = 0.25
    replay_share: float = 0.25
    imagined_episodes: int = 64
    policy_steps: int = 40
    policy_batch_size: int = 64
    policy_lr: float = 3e-3
    policy_grad_clip: float = 10.0
    policy_max_action_change: float = 0.0
    policy_max_disagreement_rise: Optional[float] = None
    policy_bootstrap: bool = False
    policy_initial_share: float = 1.0
    policy_replay_share: float = 0.0
    value_lr: float = 1e-3

    def __post_init__(self):
        for name in ("model_steps", "model_batch_size", "model_patience", "barrier_steps", "barrier_batch_size", "imagined_episodes", "policy_steps", "policy_batch_size"):
            check_positive_int(name, getattr(self, name))
        for name in ("model_lr", "barrier_lr", "policy_lr", "policy_grad_clip", "value_lr"):
            check_positive_float(name, getattr(self, name))
        check_fraction("model_lr_decay", self.model_lr_decay)
        if not (isinstance(self.model_heldout_share, (int, float)) and 0 <= self.model_heldout_share < 1):
            raise ValueError(f"model_heldout_share={self.model_heldout_share!r} is invalid: expected a number in [0, 1) (0: no early stopping).")
        if not (isinstance(self.model_recent_share, (int, float)) and 0 <= self.model_recent_share < 1):
            raise ValueError(f"model_recent_share={self.model_recent_share!r} is invalid: expected a number in [0, 1) (0: uniform batches).")
        if not (isinstance(self.policy_max_action_change, (int, float)) and self.policy_max_action_change >= 0):
            raise ValueError(f"policy_max_action_change={self.policy_max_action_change!r} is invalid: expected a number >= 0 "
                             "(0: no trust region; 0.05: at most 5% of the action's half-range, root mean square).")
        rise = self.policy_max_disagreement_rise
        if rise is not None and not (isinstance(rise, (int, float)) and rise >= 0):
            raise ValueError(f"policy_max_disagreement_rise={rise!r} is invalid: expected a number >= 0 (0: no rise; 0.1: 10%) or null (no region).")
        if not (isinstance(self.model_average_decay, (int, float)) and 0 <= self.model_average_decay < 1):
            raise ValueError(f"model_average_decay={self.model_average_decay!r} is invalid: expected a number in [0, 1) (0: no averaging).")
        if not (isinstance(self.model_nll_beta, (int, float)) and 0 <= self.model_nll_beta <= 1):
            raise ValueError(f"model_nll_beta={self.model_nll_beta!r} is invalid: expected a number in [0, 1] (0: the plain NLL).")
        if not (isinstance(self.model_region_margin, (int, float)) and self.model_region_margin >= 0):
            raise ValueError(f"model_region_margin={self.model_region_margin!r} is invalid: expected a number >= 0.")
        for name, choices in (
            ("model_data", ("state_space", "all")), ("model_normalization", ("state_space", "data", "data_each_iteration")),
            ("model_member_sampling", ("trajectory", "step")),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name}={getattr(self, name)!r} is unknown; choose one of {choices}.")
        for first, second, rest in (("state_space_share", "replay_share", "barrier's states"), ("policy_initial_share", "policy_replay_share", "policy's start states")):
            total = check_fraction(first, getattr(self, first), low_open=False) + check_fraction(second, getattr(self, second), low_open=False)
            if total > 1:
                raise ValueError(f"{first} + {second} = {total} is invalid: expected at most 1 (the rest of the {rest} are imagined).")
        if not self.policy_bootstrap and (self.policy_initial_share != 1 or self.policy_replay_share != 0):
            raise ValueError(
                f"policy_initial_share={self.policy_initial_share}, policy_replay_share={self.policy_replay_share} need "
                "policy_bootstrap=true: without a value the policy's return is J only from S0 (shares 1 and 0)."
            )


class SoftBarrierStepper(OptimizationStepper):
    """The three learning phases of one outer iteration of Algorithm 1 (method spec, section 4).

    Registered as the ``optimization_stepper`` of a stock TorchRL :class:`~torchrl.trainers.Trainer`
    with ``optim_steps_per_batch=1``: each collected batch (one outer iteration; the replay buffer is
    extended by a ``batch_process`` hook before this runs) triggers one :meth:`step`, which

    1. scores the newest real batch under the current model (``model/heldout_nll``: data the model
       has not been fitted on yet; ``model/heldout_nll_stderr`` its standard error over the batch's
       episodes), then fits the model for ``model_steps`` likelihood steps on the
       accumulated replay buffer (:func:`~sbrl.trainers.model_phase.fit_model`; only the model
       moves; the learning rate restarts each iteration and transitions leaving the model's region
       are dropped, as ``sizes`` says);
    2. trains the barrier for ``barrier_steps`` steps on imagined, replayed and S-sampled states
       (:func:`~sbrl.trainers.barrier_phase.fit_barrier`; model and policy frozen by the loss);
    3. with a ``guide`` whose ``iterations`` hold this one, first replaces the policy by the
       guided phase (:func:`~sbrl.trainers.guide_phase.guide_policy`: a plan through the model,
       tracked and distilled in imagination), and skips step 4 unless ``guide.policy_phase``;
       with ``guide.distil_on="real"`` (or ``"both"``) it plans and tracks only, arms ``collection`` (the real
       collector's :class:`~sbrl.trainers.guide_phase.GuidedCollectionPolicy`) with the tracker
       for the next ``len(guide.label_noise)`` batches, one perturbation each, and after the
       last of them fits the policy to the tracker's actions at their states (step 4 rests from
       the plan to that fit; with ``"both"`` also at the tracker's imagined runs); a tracked batch
       with more than ``guide.replan_above`` of its episodes unsafe drops the plan and plans again
       through the model just refitted on it (at most ``guide.replans`` times);
    4. updates the policy for ``policy_steps`` steps by backpropagation through the model
       (:func:`~sbrl.trainers.policy_phase.fit_policy`; model and barrier frozen), and with
       ``sizes.policy_bootstrap`` the value after each of them (``value_loss``); with
       ``sizes.policy_max_action_change`` or ``sizes.policy_max_disagreement_rise`` the update is
       then shrunk into its trust region (:func:`~sbrl.trainers.policy_phase.shrink_update`);

    and returns the phases' last diagnostics, which the trainer logs (the guided phase's as ``guide/*``). The random streams of
    iteration ``k`` are re-seeded from ``(seed, k)`` first, so a run resumed from a checkpoint draws
    what the uninterrupted run drew. Its ``state_dict`` carries the three losses (networks and
    buffers such as the lie weight and J_scale), the three optimisers and the iteration count.

    Args:
        model_loss (SDEModelLoss or None): the model's likelihood; ``None`` for a known model
            (:class:`~sbrl.envs.KnownModelEnv`): no model phase.
        barrier_loss (BarrierLoss): the barrier's loss.
        policy_loss (SoftBarrierPolicyLoss): the policy's objective (with its ``value_network``
            exactly when ``sizes.policy_bootstrap``).
        replay_buffer (ReplayBuffer): the accumulated real transitions.
        sizes (PhaseSizes): the loop sizes.
        seed (int): the run's seed.
        explode_factor (float): divergence threshold of every phase (see ``DivergenceGuard``).
        clock (PhaseClock, optional): sums each phase's wall time (``model``, ``barrier``, ``policy``); default a clock of its own.
        value_loss (ImaginedValueLoss, optional): the value's loss, exactly when ``sizes.policy_bootstrap``.
        guide (GuideConfig, optional): the guided phase's iterations and settings (default: none).
        collection (GuidedCollectionPolicy, optional): the real collector's policy, needed exactly
            when ``guide.distil_on`` is ``"real"`` or ``"both"``.
        iterations (int, optional): the run's length (``env.iterations``); at its last iteration a
            tracker still collecting (after a replan, ``guide.replans``) is distilled on the labels
            it has collected.
        true_system (ControlSystem, optional): the real system, where a simulator gives it: only
            for the diagnostics of :meth:`heldout_scores` (``model/heldout_nll_gap``, the model's
            NLL of the newest batch less the true density's, and ``model/heldout_nll_noise_free``);
            nothing the loop learns reads it.

    Example:
        >>> from torchrl.data import LazyTensorStorage
        >>> from sbrl.envs import SDEModelEnv, make
        >>> from sbrl.trainers.model_phase import collect_transitions
        >>> from sbrl.modules import DeterministicPolicy, NeuralSDE, SoftBarrier
        >>> real = make("sde2d", batch_size=8, seed=0)
        >>> model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
        >>> policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10_000)); _ = rb.extend(collect_transitions(real, 800))
        >>> sizes = PhaseSizes(model_steps=5, barrier_steps=5, policy_steps=2, policy_batch_size=4, imagined_episodes=4)
        >>> stepper = SoftBarrierStepper(SDEModelLoss(model.sde, dt=model.dt), BarrierLoss(barrier, model, policy),
        ...     SoftBarrierPolicyLoss(policy, barrier, model, horizon=10), rb, sizes, seed=0)
        >>> metrics = stepper.step(None, None)
        >>> stepper.iteration, sorted(metrics.keys())[:3]
        (1, ['barrier/eta_hat', 'barrier/lie_max', 'barrier/lie_stderr'])
    """

    def __init__(
        self,
        model_loss: SDEModelLoss | None,
        barrier_loss: BarrierLoss,
        policy_loss: SoftBarrierPolicyLoss,
        replay_buffer: ReplayBuffer,
        sizes: PhaseSizes | None = None,
        seed: int = 0,
        explode_factor: float = 1e3,
        clock=None,
        value_loss: ImaginedValueLoss | None = None,
        guide: GuideConfig | None = None,
        collection: GuidedCollectionPolicy | None = None,
        iterations: int | None = None,
        true_system: ControlSystem | None = None,
    ):
        for name, value, cls in (
            ("model_loss", model_loss, (SDEModelLoss, type(None))),
            ("barrier_loss", barrier_loss, BarrierLoss),
            ("policy_loss", policy_loss, SoftBarrierPolicyLoss),
        ):
            if not isinstance(value, cls):
                expected = " or ".join(c.__name__ for c in cls) if isinstance(cls, tuple) else cls.__name__
                raise TypeError(f"{name} must be a {expected}, got {type(value).__name__}.")
        self.model_loss, self.barrier_loss, self.policy_loss = model_loss, barrier_loss, policy_loss
        self.replay_buffer = replay_buffer
        self.sizes = sizes if sizes is not None else PhaseSizes()
        self.seed = int(seed)
        self.explode_factor = check_positive_float("explode_factor", explode_factor)
        self.model_env = barrier_loss.model_env
        s = self.sizes
        if s.policy_max_disagreement_rise is not None and int(getattr(self.model_env, "members", 1)) < 2:
            raise ValueError(
                f"policy_max_disagreement_rise={s.policy_max_disagreement_rise!r} needs an ensemble model (members > 1), but the "
                f"model env has {getattr(self.model_env, 'members', 1)}; set algo.networks.model_members, or leave the region off (null)."
            )
        self.model_optimizer = self.model_scheduler = None
        if model_loss is not None:
            self.model_optimizer = torch.optim.Adam(model_loss.sde.parameters(), lr=s.model_lr)
            self.model_scheduler = torch.optim.lr_scheduler.ExponentialLR(self.model_optimizer, gamma=s.model_lr_decay)
        self.barrier_optimizer = torch.optim.Adam(barrier_loss.barrier.parameters(), lr=s.barrier_lr)
        self.policy_optimizer = torch.optim.Adam(policy_loss.policy.parameters(), lr=s.policy_lr)
        if s.policy_bootstrap != (value_loss is not None) or s.policy_bootstrap != (policy_loss.value_network is not None):
            raise ValueError(
                f"policy_bootstrap={s.policy_bootstrap} needs a value_loss and the policy loss's value_network exactly when true; "
                f"got value_loss={type(value_loss).__name__}, value_network={type(policy_loss.value_network).__name__}."
            )
        self.value_loss = value_loss
        self.value_optimizer = None if value_loss is None else torch.optim.Adam(value_loss.value_network.parameters(), lr=s.value_lr)
        self.iteration = 0
        self.clock = PhaseClock() if clock is None else clock
        if guide is not None and not isinstance(guide, GuideConfig):
            raise TypeError(f"guide must be a GuideConfig or None, got {type(guide).__name__}.")
        self.guide = guide
        real = guide is not None and guide.tracks_real
        if real != (collection is not None) or not isinstance(collection, (GuidedCollectionPolicy, type(None))):
            raise ValueError(
                "a GuidedCollectionPolicy collection is needed exactly when guide.distil_on is 'real' or 'both' (the tracker collects the real batches); "
                f"got distil_on={None if guide is None else guide.distil_on!r} and collection={type(collection).__name__}."
            )
        self.collection = collection
        self.last_plan = None
        self.tracker = None  # the tracker collecting real batches (distil_on="real")
        self.shares_left = []  # its perturbations (shares of the action half-range) for the batches still to come
        self.labelled = []  # the (states, labels, steps) of its batches collected so far
        self.armed_share = None  # the perturbation of the batch it collects next
        self.replans_done = 0  # plans dropped because their tracker's batch was unsafe (guide.replans)
        if iterations is not None:
            check_positive_int("iterations", iterations)
        self.iterations = iterations
        if not isinstance(true_system, (ControlSystem, type(None))):
            raise TypeError(f"true_system must be a sbrl.envs.ControlSystem (the real env's .system) or None, got {type(true_system).__name__}.")
        if true_system is not None and model_loss is not None and true_system.state_dim != model_loss.sde.state_dim:
            raise ValueError(f"true_system has {true_system.state_dim} state coordinates but the model {model_loss.sde.state_dim}; "
                             "pass the system the real env steps (real_env.system).")
        self.true_system = true_system

    def _reseed(self) -> None:
        k = self.iteration
        torch.manual_seed(derived_seed(self.seed, k, SeedStream.ITERATION))
        self.model_env.rng.manual_seed(derived_seed(self.seed, k, SeedStream.MODEL_NOISE))
        self.barrier_loss.generator.manual_seed(derived_seed(self.seed, k, SeedStream.BARRIER_SAMPLES))

    @torch.no_grad()
    def heldout_nll(self, batch: TensorDictBase | None, mixture: bool = False) -> float:
        """The model's NLL of the newest real batch before it is fitted on it (NaN before the first fit or without a batch).

        Only transitions the model is fitted on count (those inside its region with ``model_data="state_space"``).
        The score is the plain NLL (:meth:`~sbrl.objectives.SDEModelLoss.nll`; an ensemble's members'
        mean) of the step as the model env takes it, its mean mapped by the env's ``project`` (the unit
        quaternion on rocket and quadrotor: what :meth:`~sbrl.envs.SDEModelEnv.transition` returns and
        imagined steps start from), also when the model trains on the beta-NLL (``model_nll_beta > 0``)
        or on the unprojected mean, so that it is comparable across runs. ``mixture=True`` scores
        the ensemble's predictive density instead, the members' mixture
        (:meth:`~sbrl.objectives.SDEModelLoss.predictive_nll`; the loop logs it as
        ``model/heldout_nll_mixture``).
        """
        return self.heldout_scores(batch)["heldout_nll" + ("_mixture" if mixture else "")]

    @torch.no_grad()
    def heldout_scores(self, batch: TensorDictBase | None, coordinates: bool = False) -> dict[str, float]:
        """:meth:`heldout_nll` both ways from one pass over the batch, their standard error, and with ``true_system`` the NLL's parts.

        Returns, keyed as the loop logs them under ``model/``:

        * ``heldout_nll`` (the members' mean NLL), ``heldout_nll_mixture`` (the mixture's) and
          ``heldout_nll_stderr``, the standard error of the first over the batch's episodes. A
          collector's batch is ``(episodes, steps)``: the error is the clustered one of
          :func:`~sbrl.stats.clustered_mean_stderr`, each episode a cluster (a flat batch: each
          transition its own); a rise of the logged NLL between two batches within about two of
          these errors is what a fixed model and policy would show from one batch to the next.
        * With ``true_system`` (a simulator's :class:`~sbrl.envs.ControlSystem`; diagnostics only),
          the NLL split where the system's noise enters (:attr:`~sbrl.envs.ControlSystem.noisy_dims`):
          ``heldout_nll_gap``, the model's NLL on the noisy coordinates less the true density's
          (:meth:`~sbrl.envs.ControlSystem.transition_nll`) on the same transitions, with its
          clustered standard error ``heldout_nll_gap_stderr``: an estimate of the expected KL
          divergence of the model's one-step density from the truth there, 0 for a perfect model
          and above 0 otherwise; and ``heldout_nll_noise_free``, the rest of ``heldout_nll``: on
          coordinates without noise (rocket's and the quadrotor's attitude and rates, cartpole's
          velocities) the true density is a point, so there the NLL has no floor and keeps
          falling as the predicted std shrinks with the fit's error (logged ``NaN`` without noise-free coordinates).
        * With ``coordinates=True`` (not logged), ``heldout_nll_coordinates``: ``heldout_nll`` per state
          coordinate, a list that sums to it (``None`` where the others are NaN).

        All are NaN before the first fit or without a batch.
        """
        out = {"heldout_nll": math.nan, "heldout_nll_mixture": math.nan, "heldout_nll_stderr": math.nan}
        if self.true_system is not None:
            out.update(heldout_nll_gap=math.nan, heldout_nll_gap_stderr=math.nan, heldout_nll_noise_free=math.nan)
        if coordinates:
            out["heldout_nll_coordinates"] = None
        if batch is None or not bool(self.model_loss.sde.normalization_fitted):
            return out
        flat, region = batch.reshape(-1), self.model_region()
        episode = torch.arange(flat.shape[0], device=flat.device) // (batch.shape[-1] if batch.ndim > 1 else 1)
        if region is not None:
            inside = inside_mask(flat, self.model_loss, Box(*region))
            flat, episode = flat[inside], episode[inside]
            if not flat.shape[0]:
                return out
        flat, episode = flat.to(self.model_env.device), episode.to(self.model_env.device)
        # the step as the model env takes it: its mean projected by the env's ``project`` (the unit quaternion), whether
        # or not the likelihood is trained on the projected mean (algo.networks.model_project_likelihood)
        per_coordinate = self.model_loss.member_nll(flat, project=self.model_env.project, coordinates=True)
        members = per_coordinate.sum(-1)
        out.update(heldout_nll=float(members.mean()), heldout_nll_mixture=float(mixture_nll(members).mean()),
                   heldout_nll_stderr=clustered_mean_stderr(members.mean(0), episode))
        if coordinates:
            out["heldout_nll_coordinates"] = per_coordinate.reshape(-1, per_coordinate.shape[-1]).mean(0).tolist()
        if self.true_system is not None:
            get, on = self.model_loss.get_input, self.true_system.noise_std.device
            gap = self.true_system.nll_gap(per_coordinate.mean(0).to(on), *(get(flat, k).to(on) for k in ("observation", "action", "next_observation")))
            gap = gap.sum(-1).to(per_coordinate.device)
            rest = [d for d in range(per_coordinate.shape[-1]) if d not in self.true_system.noisy_dims]
            out.update(heldout_nll_gap=float(gap.mean()), heldout_nll_gap_stderr=clustered_mean_stderr(gap, episode),
                       heldout_nll_noise_free=float(per_coordinate[..., rest].sum(-1).mean()) if rest else math.nan)
        return out

    def _fit_model(self, newest: int = 0):
        s = self.sizes
        if s.model_lr_restart:
            for group in self.model_optimizer.param_groups:
                group["lr"] = group["initial_lr"] = s.model_lr
            self.model_scheduler = torch.optim.lr_scheduler.ExponentialLR(self.model_optimizer, gamma=s.model_lr_decay)
        return self.fit_model(s.model_steps, s.model_batch_size, optimizer=self.model_optimizer, scheduler=self.model_scheduler,
                              recent=newest, recent_share=s.model_recent_share)

    def fit_model(self, steps: int, batch_size: int, **kwargs):
        """:func:`~sbrl.trainers.model_phase.fit_model` on the replay buffer under this loop's data rule and normalisation.

        ``kwargs`` go to ``fit_model`` (an optimiser and scheduler, or ``lr`` for a fresh Adam): the
        final measurement refits the model this way.
        """
        s, spec = self.sizes, self.model_env.safety_spec
        known, region = s.model_normalization == "state_space", self.model_region()
        return fit_model(
            self.model_loss, self.replay_buffer, steps, batch_size, explode_factor=self.explode_factor,
            state_space=None if region is None else Box(*region),
            state_box=spec.state_box() if known else None,
            action_box=(self.model_env.action_low, self.model_env.action_high) if known else None,
            clamp_box=region, refit_state_input=s.model_normalization == "data_each_iteration",
            heldout_share=s.model_heldout_share, patience=s.model_patience, average_decay=s.model_average_decay,
            linear_least_squares=s.model_linear_least_squares, **kwargs,
        )

    @torch.no_grad()
    def disagreement(self, episodes: int = 64) -> float:
        """The ensemble's disagreement where the policy goes: the mean over imagined states of the
        norm of the members' spread (std) of the predicted next-state mean, in state units."""
        states = imagined_states(self.model_env, self.policy_loss.policy, episodes)
        return float(self.model_env.member_spread(states, policy_action(self.policy_loss.policy, states)).mean())

    def model_region(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The box the model is fitted in (``None`` with ``model_data="all"``)."""
        if self.sizes.model_data != "state_space":
            return None
        return model_region(self.model_env.safety_spec, self.sizes.model_region_margin)

    def step(self, trainer, sub_batch: TensorDictBase | None) -> TensorDict:
        """Run the three phases once; ``sub_batch`` (the newest real batch) is only scored, the phases read the replay buffer."""
        self._reseed()
        s = self.sizes
        metrics = {}
        if self.model_loss is not None:  # a known model (KnownModelEnv) has no model phase
            scores = self.heldout_scores(sub_batch)
            if self.model_env.members == 1:  # one network: the mixture is the NLL itself
                del scores["heldout_nll_mixture"]
            fit = self.clock.timed("model", self._fit_model, 0 if sub_batch is None else sub_batch.numel())
            metrics = {"model/nll": fit.nll[-1], **{f"model/{k}": v for k, v in scores.items()}, "model/mse": fit.mse,
                       "model/pred_std": fit.pred_std, "model/steps": len(fit.nll)}
            if self.model_env.members > 1:
                metrics["model/disagreement"] = self.disagreement()

        policy = self.policy_loss.policy
        guided = self.guide is not None and self.iteration in self.guide.iterations
        generator = torch.Generator().manual_seed(derived_seed(self.seed, self.iteration, SeedStream.GUIDE))
        tracking = self.tracker is not None  # the batch just collected was the tracker's
        replan = False
        if tracking:
            labelled = self.collection.take()
            unsafe = float(unsafe_episodes(sub_batch).float().mean()) if sub_batch is not None else 0.0
            metrics["guide/tracked_unsafe_share"] = unsafe
            last = self.iterations is not None and self.iteration == self.iterations - 1  # no batch left for a new plan
            replan = unsafe > self.guide.replan_above and self.replans_done < self.guide.replans and not last
            if replan:  # the plan fails on the real system: drop its labels, plan again through the model refitted on its runs
                self.tracker, self.labelled, self.shares_left = None, [], []
                self.replans_done += 1
            else:
                self.labelled.append(labelled)
            if self.labelled and (not self.shares_left or last):
                states, labels, steps = (torch.cat(parts).to(self.model_env.device) for parts in zip(*self.labelled))
                metrics["guide/real_labelled_states"] = states.shape[0]
                if self.guide.fit_gains == "refitted":  # the same plan, its gains through the model refitted on the tracker's runs
                    self.tracker = self.clock.timed("guide", track_plan, self.model_env, self.guide, *self.last_plan)
                    if self.guide.relabel_real:
                        with torch.no_grad():
                            labels = self.tracker.to(states.device).act(steps, states)
                if self.guide.distil_on == "both":  # the tracker on imagined runs through the model refitted on its real ones
                    more, more_labels, metrics["guide/tracker_imagined_safe_rate"] = self.clock.timed(
                        "guide", imagined_labels, self.model_env, self.tracker, self.guide, generator)
                    states, labels = torch.cat([states, more]), torch.cat([labels, more_labels])
                out = self.clock.timed("guide", imitate_tracker, self.model_env, policy, self.tracker, states, labels, self.guide, generator,
                                       self.explode_factor)
                metrics.update({f"guide/{k}": v for k, v in out.items()})
                self.tracker, self.labelled, self.shares_left = None, [], []
            metrics["guide/replans"] = self.replans_done
        if (guided or replan) and self.guide.tracks_real:
            if self.tracker is not None:
                raise RuntimeError(f"iteration {self.iteration} plans again while the last plan's tracker still collects; "
                                   "space algo.guide.iterations by more than len(algo.guide.label_noise).")
            clock = time.perf_counter()
            plan, tracker = self.clock.timed("guide", plan_through_model, self.model_env, self.guide, policy, self.last_plan)
            self.last_plan, self.tracker, self.shares_left = (plan.states, plan.actions), tracker, list(self.guide.label_noise)
            metrics.update({f"guide/{k}": v for k, v in plan_metrics(self.model_env, plan, tracker, self.guide.episodes).items()})
            metrics["guide/seconds"] = time.perf_counter() - clock
        elif guided:
            result = self.clock.timed("guide", guide_policy, self.model_env, policy, self.guide, self.last_plan, generator,
                                      self.explode_factor)
            self.last_plan = (result.plan.states, result.plan.actions)
            metrics.update({f"guide/{k}": v for k, v in result.metrics.items()})
        self._arm_collection()
        if not (self.tracker is not None and self.guide.barrier_rests):  # it rests while a tracker collects in the policy's place
            self._fit_barrier(policy, metrics)

        starts = None
        if s.policy_bootstrap:
            replayed = self.replay_buffer[:].get("observation").to(self.model_env.device) if s.policy_replay_share else None
            starts = visited_state_sampler(
                self.model_env, policy, s.policy_batch_size, s.policy_initial_share, s.imagined_episodes,
                replay_states=replayed, replay_share=s.policy_replay_share, uniform_from="initial",
            )
        if not (guided or tracking) or self.guide.policy_phase:
            before = copy.deepcopy(policy.state_dict())
            policy_out = self.clock.timed(
                "policy", fit_policy, self.policy_loss, self.policy_optimizer, s.policy_steps, s.policy_batch_size, s.policy_grad_clip,
                self.explode_factor, starts, self.value_loss, self.value_optimizer,
            )
            metrics.update({f"policy/{k}": v for k, v in policy_out.items()})
            metrics.update(self._trust_region(policy, before, sub_batch))
        self.iteration += 1
        return TensorDict({k: torch.tensor(float(v)) for k, v in metrics.items()}, batch_size=[])

    def _trust_region(self, policy, before: dict, batch: TensorDictBase | None) -> dict:
        """The policy's action change at the newest real batch's states, and the trust regions' limits on the update (``sizes``)."""
        s, out = self.sizes, {}
        states = None if batch is None else batch.reshape(-1).get("observation").to(self.model_env.device)
        region = self.model_region()
        if states is not None and region is not None:
            states = states[Box(*region).contains(states)]
        half = (self.model_env.action_high - self.model_env.action_low) / 2
        if states is not None and states.shape[0]:
            out["policy/action_change"] = action_change(policy, before, states, half)
            if s.policy_max_action_change:
                limited = shrink_update(policy, before, lambda: action_change(policy, before, states, half), s.policy_max_action_change)
                out.update({"policy/action_change_limited": limited["measure_limited"], "policy/step_scale": limited["step_scale"]})
        if s.policy_max_disagreement_rise is not None:
            noise = self.model_env.rng.get_state()

            def measure() -> float:  # the same start states, members and noise for every policy read
                self.model_env.rng.set_state(noise)
                return self.disagreement()

            with weights_loaded(policy, before):
                base = measure()
            limited = shrink_update(policy, before, measure, (1 + s.policy_max_disagreement_rise) * base)
            out.update({"policy/disagreement_before": base, "policy/disagreement_after": limited["measure_limited"],
                        "policy/disagreement_update": limited["measure"],
                        "policy/step_scale": limited["step_scale"] * out.get("policy/step_scale", 1.0)})
        return out

    def _fit_barrier(self, policy, metrics: dict) -> None:
        """The barrier phase: ``barrier_steps`` on states the policy visits in imagination, S and the replay; its numbers into ``metrics``."""
        s = self.sizes
        replayed = self.replay_buffer[:].get("observation").to(self.model_env.device) if s.replay_share else None
        sampler = visited_state_sampler(
            self.model_env, policy, s.barrier_batch_size, s.state_space_share, s.imagined_episodes,
            replay_states=replayed, replay_share=s.replay_share,
        )
        barrier = self.clock.timed(
            "barrier", fit_barrier, self.barrier_loss, sampler, s.barrier_steps, optimizer=self.barrier_optimizer, explode_factor=self.explode_factor
        )
        metrics.update({f"barrier/{k}": v for k, v in barrier.last.items()})
        metrics["barrier/loss"] = barrier.loss[-1]

    def _arm_collection(self) -> None:
        """Arm the collection policy with the tracker and its next perturbation for the next batch, or disarm it."""
        if self.collection is None:
            return
        if self.tracker is None:
            self.collection.disarm()
            return
        half = (self.model_env.action_high - self.model_env.action_low) / 2
        self.armed_share = float(self.shares_left.pop(0))
        self.collection.arm(self.tracker, self.armed_share * half.cpu())

    _STATEFUL = (
        "model_loss", "barrier_loss", "policy_loss", "model_optimizer", "model_scheduler", "barrier_optimizer", "policy_optimizer",
        "value_loss", "value_optimizer",
    )

    def state_dict(self) -> dict:
        state = {name: getattr(self, name).state_dict() for name in self._STATEFUL if getattr(self, name) is not None}
        if self.last_plan is not None:
            state["guide_plan"] = {"states": self.last_plan[0], "actions": self.last_plan[1]}
        if self.tracker is not None:  # a tracker between batches: its buffers, the perturbations to come, the labels so far
            labelled = [torch.cat(parts) for parts in zip(*self.labelled)] if self.labelled else []
            state["guide_tracking"] = {"tracker": self.tracker.state_dict(), "shares_left": [self.armed_share, *self.shares_left],
                                       "labelled": labelled}
        if self.replans_done:
            state["guide_replans"] = self.replans_done
        return dict(state, iteration=self.iteration, sizes=asdict(self.sizes))

    def load_state_dict(self, state_dict: dict) -> None:
        # a field the checkpoint's version did not have ran as its default does (new fields keep the old behaviour there)
        written, current = {**asdict(PhaseSizes()), **state_dict["sizes"]}, asdict(self.sizes)
        if written != current:
            differ = {k: (written.get(k), current.get(k)) for k in sorted(set(written) | set(current)) if written.get(k) != current.get(k)}
            raise ValueError(
                f"the checkpoint was written with other loop sizes (field: (checkpoint's, this run's)) {differ}; "
                "resume with the configuration it was written with, or start in a new directory."
            )
        self.iteration = int(state_dict["iteration"])
        plan = state_dict.get("guide_plan")
        self.last_plan = None if plan is None else (plan["states"], plan["actions"])
        tracking = state_dict.get("guide_tracking")
        self.tracker, self.shares_left, self.labelled = None, [], []
        self.replans_done = int(state_dict.get("guide_replans", 0))
        if tracking is not None:
            if self.collection is None:
                raise ValueError("the checkpoint was written while a tracker collected real batches (algo.guide.distil_on=real); "
                                 "resume with the configuration it was written with.")
            self.tracker = TrajectoryTracker.from_buffers(tracking["tracker"])
            self.shares_left = list(tracking["shares_left"])
            if tracking["labelled"] and len(tracking["labelled"]) != 3:
                raise ValueError("the checkpoint's tracked labels have no steps (written by an older sbrl); "
                                 "finish the run with that version or start in a new directory.")
            self.labelled = [tuple(tracking["labelled"])] if tracking["labelled"] else []
        self._arm_collection()
        for name in self._STATEFUL:
            if getattr(self, name) is not None:
                getattr(self, name).load_state_dict(state_dict[name])
