"""``algo=soft_barrier``: Algorithm 1 of the soft-barrier method as a stock TorchRL trainer, and its final measurement."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from sbrl.configs import BarrierLossConfig
from sbrl.envs import KnownModelEnv, SDEModelEnv
from sbrl.certificates import GridTooLarge, data_only_bound, grid_check, grid_lower_bound
from sbrl.evaluation import ImaginedEvaluationHook, ModelMismatchHook, SafetyEvaluation, practical_lower_bound, rollout_policy
from sbrl.modules import DeterministicPolicy, GridBarrier, NeuralSDE, NeuralSDEEnsemble, SoftBarrier, make_value_network
from sbrl.objectives import ImaginedValueLoss, SDEModelLoss
from sbrl.plotting import plot_barrier_levels, plot_series, save_figure
from sbrl.trainers.algorithms.common import (
    TrainingRun, attach_common_hooks, check_input_features, exploration_policy, finite, make_collector, make_input_features, make_real_env,
    positive_int, stock_trainer,
)
from sbrl.trainers.barrier_phase import LR_SCHEDULES, imagined_states
from sbrl.trainers.accounting import PhaseClock
from sbrl.trainers.checkpointing import load_checkpoint
from sbrl.trainers.common import SeedStream, derived_seed
from sbrl.trainers.guide_phase import GuideConfig, GuidedCollectionPolicy
from sbrl.trainers.replay import AccumulatingReplay
from sbrl.trainers.soft_barrier_stepper import PhaseSizes, SoftBarrierStepper
from sbrl.trainers.trainer_state import last_logged, log_history


def loss_kwargs(node: DictConfig) -> dict:
    """A loss config node's keyword arguments (its ``_target_`` and ``_partial_`` left out)."""
    return {k: v for k, v in OmegaConf.to_container(node, resolve=True).items() if not k.startswith("_")}


def check_real_distillation(guide: GuideConfig, iterations: int) -> None:
    """With ``distil_on="real"`` each plan's tracker collects the next ``len(label_noise)`` batches (and one more per replan): they must fit in the run and not overlap.

    A replan of the last plan shortens its schedule instead: the run's last iteration distils what it has collected.
    """
    n, planned = len(guide.label_noise), sorted(guide.iterations)
    for first, second in zip(planned, planned[1:]):
        if second <= first + n + guide.replans:
            raise ValueError(
                f"algo.guide.iterations={planned}: with algo.guide.distil_on=real the plan of iteration {first} is tracked on the next "
                f"{n} real batches (one per algo.guide.label_noise share) and up to algo.guide.replans={guide.replans} more, "
                f"so the next plan can come at iteration {first + n + guide.replans + 1} at the earliest."
            )
    if planned[-1] + n >= iterations:
        raise ValueError(
            f"algo.guide.iterations={planned} with algo.guide.distil_on=real: the plan of iteration {planned[-1]} is tracked on "
            f"{n} more real batches and distilled at iteration {planned[-1] + n}, beyond env.iterations={iterations}; "
            f"raise env.iterations to at least {planned[-1] + n + 1} or plan earlier."
        )


def stepper_iterations(cfg: DictConfig) -> int:
    """The outer iterations that run the three phases: ``env.iterations`` less all but the last random batch.

    TorchRL's ``Trainer`` takes no optimisation step until ``algo.init_random_batches`` batches of
    random actions are in, so the first step comes after the last of them.

    Example:
        >>> from omegaconf import OmegaConf
        >>> stepper_iterations(OmegaConf.create({"env": {"iterations": 24}, "algo": {"init_random_batches": 3}}))
        22
    """
    return int(cfg.env.iterations) - max(int(cfg.algo.init_random_batches) - 1, 0)


def guide_config(algo: DictConfig) -> GuideConfig | None:
    """``algo.guide`` as a :class:`~sbrl.trainers.guide_phase.GuideConfig` (checked), ``None`` where it lists no iteration."""
    guide = GuideConfig(**OmegaConf.to_container(algo.guide, resolve=True))
    return guide if guide.iterations else None


def load_policy_init(policy: DeterministicPolicy, path: str) -> None:
    """Load the state_dict at ``path`` (``weights_only=True``) into ``policy``, or say which keys or shapes do not fit."""
    state = load_checkpoint(path)
    own = policy.state_dict()
    if not isinstance(state, dict) or set(state) != set(own) or any(tuple(state[k].shape) != tuple(own[k].shape) for k in own):
        got = {k: tuple(v.shape) for k, v in state.items()} if isinstance(state, dict) else type(state).__name__
        raise ValueError(
            f"algo.networks.policy_init={path!r} does not fit the policy: expected {{key: shape}} "
            f"{ {k: tuple(v.shape) for k, v in own.items()} }, got {got}; save a DeterministicPolicy of the same "
            "algo.networks.policy_hidden, policy_depth and policy_features."
        )
    policy.load_state_dict(state)


@dataclass
class SoftBarrierRun(TrainingRun):
    """The soft barrier's run: its networks and model for the final bound and the pictures."""

    barrier: SoftBarrier = None
    model_env: SDEModelEnv = None
    model_loss: SDEModelLoss = None
    replay: AccumulatingReplay = None
    barrier_loss_kwargs: dict = None
    grid_barrier: GridBarrier | None = None  # the final measurement's, where algo.bound.grid_barrier_spacing asks for it

    curves = TrainingRun.curves + ("barrier/eta_hat", "barrier/lie_max", "policy/imagined_return", "model/nll", "model/heldout_nll", "model/heldout_nll_mixture", "model/heldout_nll_gap", "model/disagreement", "model/delta_*")

    def final_measurement(self, cfg: DictConfig, evaluation: SafetyEvaluation) -> dict:
        """The practical bound of the selected policy (``algo.bound``), after a longer model fit on the run's real data."""
        bound_cfg = cfg.algo.bound
        if bound_cfg.model_steps and self.model_loss is not None:
            # the loop's decayed learning rate leaves the model under-fitted where the last policies went
            torch.manual_seed(derived_seed(cfg.seed, SeedStream.FINAL_REFIT))
            self.trainer.optimization_stepper.fit_model(bound_cfg.model_steps, bound_cfg.model_batch_size, lr=bound_cfg.model_lr)
        bound = practical_lower_bound(
            self.real_env, self.model_env, self.policy, self.barrier, steps=bound_cfg.steps, episodes=bound_cfg.episodes,
            batch_size=bound_cfg.batch_size, seed=derived_seed(cfg.seed, SeedStream.BOUND), safe_rate=evaluation.safe_rate,
            loss_kwargs=dict(self.barrier_loss_kwargs, **bound_cfg.loss), pin_unsafe=bound_cfg.pin_unsafe,
            state_space_share=bound_cfg.state_space_share, lr_schedule=bound_cfg.lr_schedule, samples=bound_cfg.samples,
        )
        certificates = self.certificates(cfg, bound)
        history = log_history(self.trainer)
        diagnostics = {k: [finite(v) for v in vs] for k, vs in history.items() if k.startswith("model/")}
        return {
            "bound": {k: (finite(v) if isinstance(v, float) else v) for k, v in bound.as_dict().items()},
            "headline_bound": bound.headline_value,
            "practical_bound": bound.practical,
            **certificates,
            "model_diagnostics": diagnostics,  # per iteration: the fitted and held-out NLL, Delta under the current policy
        }

    def certificates(self, cfg: DictConfig, bound) -> dict:
        """The data-only bound and (2-D systems) the grid check of the trained barrier on the plain Su, and the grid barrier's bound (``algo.bound``)."""
        out, bound_cfg = {}, cfg.algo.bound
        expectation = self.barrier_loss_kwargs.get("expectation")
        if bound_cfg.heldout_episodes:
            runs = rollout_policy(self.real_env, self.policy, bound_cfg.heldout_episodes, derived_seed(cfg.seed, SeedStream.HELDOUT_RUNS))
            data_only = data_only_bound(self.model_env, self.policy, self.barrier, runs, episodes=bound_cfg.episodes,
                                        seed=derived_seed(cfg.seed, SeedStream.BOUND), expectation=expectation, samples=bound_cfg.samples)
            out["data_only_bound"] = dict(
                {k: (finite(v) if isinstance(v, float) else v) for k, v in data_only.as_dict().items()},
                real_env_steps=int(bound_cfg.heldout_episodes) * int(self.real_env.horizon),  # reported, like the final evaluation
            )
        if bound_cfg.grid_per_side and self.real_env.system.state_dim != 2:
            out["grid_check"] = {"null": f"the grid check covers 2-D state spaces only; this one has {self.real_env.system.state_dim} dimensions"}
        elif bound_cfg.grid_per_side:
            eta, lam_u = (out["data_only_bound"]["eta"], out["data_only_bound"]["lam_u"]) if "data_only_bound" in out else (None, None)
            try:
                check = grid_check(self.model_env, self.policy, self.barrier, bound_cfg.grid_per_side, expectation, eta=eta, lam_u=lam_u)
            except ValueError as error:  # a set the grid cannot cover: the reason, not a lost run
                out["grid_check"] = {"null": str(error)}
            else:
                out["grid_check"] = {k: (finite(v) if isinstance(v, float) else v) for k, v in check.as_dict().items()}
        if bound_cfg.grid_barrier_spacing and self.real_env.system.state_dim == 2:
            try:
                synthesised, self.grid_barrier = grid_lower_bound(
                    self.real_env, self.model_env, self.policy, episodes=bound_cfg.episodes, seed=derived_seed(cfg.seed, SeedStream.BOUND),
                    expectation=expectation, safe_rate=bound.safe_rate, fine_spacing=bound_cfg.grid_barrier_spacing,
                    spacing=max(0.05, bound_cfg.grid_barrier_spacing),
                    max_nodes=bound_cfg.grid_barrier_max_nodes, return_barrier=True, samples=bound_cfg.samples,
                )
            except GridTooLarge as error:  # the grid's size depends on where the final policy goes: known only now
                out["grid_barrier_bound"] = {"null": f"{error} (algo.bound.grid_barrier_spacing, algo.bound.grid_barrier_max_nodes)"}
            else:
                out["grid_barrier_bound"] = {k: (finite(v) if isinstance(v, float) else v) for k, v in synthesised.as_dict().items()}
        return out

    @torch.no_grad()
    def imagined_states(self) -> torch.Tensor:
        d = self.real_env.system.state_dim
        return imagined_states(self.model_env, self.policy, 100).reshape(100, -1, d).cpu()

    def plots(self, cfg: DictConfig, run_dir: Path, states: torch.Tensor, unsafe: torch.Tensor) -> list[Path]:
        """``trajectories.png``, ``barrier.png`` (level sets on a 2-D system, B along the real runs otherwise), ``grid_barrier.png`` (the grid barrier's level sets, where one was synthesised) and ``curves.png``."""
        saved = [self.trajectories_plot(cfg, run_dir, states, unsafe)]
        system = self.real_env.system
        fig, ax = plt.subplots(figsize=(5, 4))
        if system.state_dim == 2:
            plot_barrier_levels(ax, self.barrier, system.safety_spec, names=list(system.state_names[:2]), title="barrier level sets")
        else:
            with torch.no_grad():
                values = self.barrier.value(states.to(self.real_env.device)).squeeze(-1)
            plot_series(ax, values, unsafe, "B(s)", title="barrier along real trajectories")
        saved.append(save_figure(fig, run_dir / "barrier.png"))
        if self.grid_barrier is not None:
            fig, ax = plt.subplots(figsize=(5, 4))
            plot_barrier_levels(ax, self.grid_barrier, system.safety_spec, names=list(system.state_names[:2]),
                                title="grid barrier (value iteration) level sets")
            saved.append(save_figure(fig, run_dir / "grid_barrier.png"))
        curves = self.curves_plot(run_dir)
        return saved + ([curves] if curves is not None else [])


class SoftBarrierAlgorithm:
    """Builder of the soft-barrier method's run (``algo=soft_barrier``; schema :class:`sbrl.configs.SoftBarrierAlgoConfig`)."""

    @staticmethod
    def iterations(cfg: DictConfig) -> tuple[str, int]:
        return "env.iterations", cfg.env.iterations

    @staticmethod
    def check(cfg: DictConfig) -> None:
        algo = cfg.algo
        sizes = PhaseSizes(**algo.loop)
        guide = guide_config(algo)
        if not isinstance(algo.init_random_batches, int) or algo.init_random_batches < 0:
            raise ValueError(f"algo.init_random_batches={algo.init_random_batches!r} is invalid: expected an integer >= 0 (0: the policy collects from the start).")
        if guide is not None and guide.tracks_real:
            check_real_distillation(guide, stepper_iterations(cfg))
        if sizes.policy_bootstrap and not algo.policy.gamma < 1:
            raise ValueError(
                f"algo.policy.gamma={algo.policy.gamma!r} is invalid with algo.loop.policy_bootstrap=true: expected gamma < 1 "
                "(e.g. algo.policy.gamma=0.97), since the value of imagined rollouts carries no time-to-go."
            )
        for key, value in algo.networks.items():
            if key not in ("barrier_pin_unsafe", "model_angle_features", "model_body_fixed_actuators", "model_body_frame", "model_frame_invariant", "model_input_clip", "model_kinematics",
                           "model_project_likelihood", "policy_features", "policy_init"):
                positive_int(f"algo.networks.{key}", value)
        if algo.networks.model_frame_invariant and not algo.networks.model_body_frame:
            raise ValueError(
                "algo.networks.model_frame_invariant=true needs algo.networks.model_body_frame=true (the invariant inputs are the "
                "body frame's); set both, or neither."
            )
        if algo.networks.model_body_fixed_actuators and not (
            algo.networks.model_frame_invariant and algo.networks.model_kinematics and algo.networks.model_project_likelihood
        ):
            raise ValueError(
                "algo.networks.model_body_fixed_actuators=true needs algo.networks.model_frame_invariant=true (with model_body_frame=true: "
                "the drift's inputs are the invariant frame's), model_kinematics=true and model_project_likelihood=true (the attitude's drift "
                "is then the kinematics prior's alone, exact once the step is projected); set them, or leave it false."
            )
        if not algo.networks.model_input_clip > 0:
            raise ValueError(f"algo.networks.model_input_clip={algo.networks.model_input_clip!r} is invalid: expected a number > 0.")
        check_input_features("algo.networks.policy_features", algo.networks.policy_features)
        if stepper_iterations(cfg) < 1:
            raise ValueError(
                f"algo.init_random_batches={algo.init_random_batches} leaves no batch for the policy within env.iterations={cfg.env.iterations}: "
                "expected at most env.iterations random batches (rocket's tuning sets 3): raise env.iterations or lower algo.init_random_batches."
            )
        init = algo.networks.policy_init
        if init is not None and not Path(init).is_file():
            raise FileNotFoundError(
                f"algo.networks.policy_init={init!r}: no such file; give the path of a saved DeterministicPolicy "
                "state_dict (torch.save(policy.state_dict(), path)), or null to start from random weights."
            )
        if algo.model not in ("learned", "known"):
            raise ValueError(f"algo.model={algo.model!r} is unknown; choose learned (the neural SDE) or known (the system's own step).")
        spacing = algo.bound.grid_barrier_spacing
        if not (isinstance(spacing, (int, float)) and spacing >= 0):
            raise ValueError(f"algo.bound.grid_barrier_spacing={spacing!r} is invalid: expected a number >= 0 (0: no grid barrier; "
                             "0.005 is what the sde2d known answers need).")
        positive_int("algo.bound.grid_barrier_max_nodes", algo.bound.grid_barrier_max_nodes)
        if algo.expectation.rule not in ("quadrature", "monte_carlo"):
            raise ValueError(f"algo.expectation.rule={algo.expectation.rule!r} is unknown; choose quadrature or monte_carlo.")
        unknown = sorted(set(algo.bound.loss) - set(OmegaConf.structured(BarrierLossConfig)))
        if unknown:
            raise ValueError(
                f"algo.bound.loss has unknown key(s) {unknown}; it updates algo.barrier, whose keys are: "
                f"{', '.join(k for k in OmegaConf.structured(BarrierLossConfig) if not k.startswith('_'))}."
            )
        for path in ("algo.bound.steps", "algo.bound.episodes", "algo.bound.samples", "algo.bound.batch_size"):
            positive_int(path, OmegaConf.select(cfg, path))
        for key, zero in (("model_steps", "no final refit"), ("heldout_episodes", "no data-only bound"), ("grid_per_side", "no grid check")):
            value = algo.bound[key]
            if not isinstance(value, int) or value < 0 or (key == "grid_per_side" and value == 1):
                raise ValueError(f"algo.bound.{key}={value!r} is invalid: expected an integer >= 0 (0: {zero}){' other than 1' if key == 'grid_per_side' else ''}.")
        if algo.bound.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"algo.bound.lr_schedule={algo.bound.lr_schedule!r} is unknown; choose one of {', '.join(LR_SCHEDULES)}.")
        if not 0 <= algo.bound.state_space_share <= 1:
            raise ValueError(f"algo.bound.state_space_share={algo.bound.state_space_share!r} is invalid: expected a number in [0, 1].")

    @staticmethod
    def make_policy(cfg: DictConfig, real) -> DeterministicPolicy:
        """The run's policy network for the env ``real``, its weights freshly initialised (a run's are in its ``policy.pt``)."""
        net = cfg.algo.networks
        features = make_input_features(net.policy_features, real.system)
        return DeterministicPolicy.from_env(real, hidden=net.policy_hidden, depth=net.policy_depth, features=features)

    @staticmethod
    def build(cfg: DictConfig, run_dir: Path, done_frames: int, extra) -> SoftBarrierRun:
        net, algo = cfg.algo.networks, cfg.algo
        torch.manual_seed(derived_seed(cfg.seed, SeedStream.NETWORKS))  # the networks' initial weights
        real = make_real_env(cfg)
        device = real.device
        system = real.system
        model_seed = derived_seed(cfg.seed, SeedStream.MODEL_ENV)
        if algo.model == "known":
            model_env, model_loss = KnownModelEnv.from_env(real, batch_size=None, device=device, seed=model_seed), None
        else:
            sizes_of = dict(hidden=net.model_hidden, depth=net.model_depth, input_clip=net.model_input_clip)
            if net.model_kinematics:
                if system.kinematics(torch.zeros(1, system.state_dim, device=device)) is None:
                    raise ValueError(
                        f"algo.networks.model_kinematics=true, but the system {system.name!r} defines no kinematics "
                        "(ControlSystem.kinematics returns None); set it to false, or define kinematics on the system."
                    )
                sizes_of["drift_prior"] = system.kinematics
            if net.model_angle_features:
                if not system.angle_coordinates:
                    raise ValueError(
                        f"algo.networks.model_angle_features=true, but the system {system.name!r} has no angle coordinates "
                        "(ControlSystem.angle_coordinates is empty); set it to false, or name the angles on the system."
                    )
                sizes_of["angles"] = system.angle_coordinates
            if net.model_body_frame:
                frame = system.model_frame(invariant=net.model_frame_invariant, body_fixed_actuators=net.model_body_fixed_actuators)
                if frame is None:
                    raise ValueError(
                        f"algo.networks.model_body_frame=true, but the system {system.name!r} has no body frame "
                        "(ControlSystem.model_frame returns None; the rocket and the quadrotor have one); set it to false."
                    )
                sizes_of["frame"] = frame
            if net.model_members == 1:
                sde = NeuralSDE(system.state_dim, system.action_dim, **sizes_of).to(device)
            else:
                sde = NeuralSDEEnsemble(system.state_dim, system.action_dim, members=net.model_members, **sizes_of).to(device)
            model_env = SDEModelEnv.from_env(
                real, sde, batch_size=None, device=device, seed=model_seed,
                member_sampling=algo.loop.model_member_sampling, pessimistic=algo.loop.model_pessimistic,
                project=system.project if net.model_kinematics else None,
            )
            model_loss = SDEModelLoss(sde, dt=model_env.dt, beta=algo.loop.model_nll_beta, project=model_env.project if net.model_project_likelihood else None)
        policy = SoftBarrierAlgorithm.make_policy(cfg, real).to(device)
        if net.policy_init is not None:
            load_policy_init(policy, net.policy_init)
        barrier = SoftBarrier.from_spec(
            real.safety_spec, pin_unsafe=net.barrier_pin_unsafe, hidden=net.barrier_hidden, depth=net.barrier_depth
        ).to(device)
        expectation = instantiate(algo.expectation)
        barrier_loss = instantiate(algo.barrier)(barrier, model_env, policy, expectation=expectation, seed=derived_seed(cfg.seed, SeedStream.BARRIER_LOSS))
        sizes = PhaseSizes(**algo.loop)
        value = make_value_network(model_env, net.value_hidden, net.value_depth).to(device) if sizes.policy_bootstrap else None
        # the known model is one exact model: the members' disagreement is 0 there, so a tuning's penalty of it is 0 too
        known = {"disagreement_weight": 0.0} if algo.model == "known" else {}
        policy_loss = instantiate(algo.policy)(policy, barrier, model_env, expectation=expectation, value_network=value, **known)
        value_loss = None if value is None else ImaginedValueLoss(value, gamma=policy_loss.gamma, lmbda=policy_loss.lmbda)
        frames_per_batch = int(real.batch_size.numel()) * int(real.horizon)
        total_frames = frames_per_batch * cfg.env.iterations
        replay = AccumulatingReplay(total_frames, device=device)
        clock = PhaseClock()
        guide = guide_config(algo)
        collection = exploration_policy(policy, real.action_spec, algo.exploration_std)
        if guide is not None and guide.tracks_real:  # the plan's tracker collects some batches in the policy's place
            collection = GuidedCollectionPolicy(collection)
        stepper = SoftBarrierStepper(model_loss, barrier_loss, policy_loss, replay.buffer, sizes, seed=cfg.seed, clock=clock, value_loss=value_loss,
                                     guide=guide, collection=collection if isinstance(collection, GuidedCollectionPolicy) else None,
                                     iterations=stepper_iterations(cfg), true_system=real.system)
        collector = make_collector(
            cfg, real, collection,
            frames_per_batch, max(total_frames - done_frames, frames_per_batch), done_frames // frames_per_batch,
            init_random_frames=max(0, int(algo.init_random_batches) * frames_per_batch - done_frames),
        )
        trainer = stock_trainer(cfg, collector, policy_loss, stepper, total_frames, run_dir)
        mismatch = ModelMismatchHook(real, model_env, policy, seed=derived_seed(cfg.seed, SeedStream.MODEL_MISMATCH))
        hooks = attach_common_hooks(
            cfg, trainer, collector, real, policy, barrier, replay, run_dir, extra, lambda: last_logged(trainer, "barrier/eta_hat"),
            diagnostics=[mismatch] if model_loss is not None else [], clock=clock,
            imagined=ImaginedEvaluationHook(model_env, policy, episodes=cfg.evaluation.episodes, seed=derived_seed(cfg.seed, SeedStream.IMAGINED_EVALUATION)),
        )
        return SoftBarrierRun(
            trainer=trainer, real_env=real, policy=policy, hooks=hooks,
            frames_per_batch=frames_per_batch, total_frames=total_frames, barrier=barrier, model_env=model_env,
            model_loss=model_loss, replay=replay, barrier_loss_kwargs=dict(loss_kwargs(algo.barrier), expectation=expectation),
        )

