"""Factories of ``sbrl-train`` (:mod:`sbrl.train`): config checks, the run's pieces and its report.

Like TorchRL's ``sota-implementations/*/utils.py``: each factory turns one section of the resolved
Hydra config (``conf/train.yaml`` with its ``env``, ``algo`` and ``logger`` groups) into objects.
An algorithm is a builder in :data:`ALGORITHMS` that returns a :class:`TrainingRun` whose
``trainer`` is a stock TorchRL :class:`~torchrl.trainers.Trainer`.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.modules import AdditiveGaussianModule
from torchrl.trainers import Trainer, TrainerHookBase, UpdateWeights

from sbrl.checkpointing import CheckpointHook
from sbrl.cmdp_stepper import CMDPStepper, Constraint, PPOSizes
from sbrl.envs import SDEModelEnv
from sbrl.envs.registry import SYSTEMS
from sbrl.evaluation import SafetyEvaluationHook
from sbrl.modules import DeterministicPolicy, GaussianExpectation, NeuralSDE, SoftBarrier
from sbrl.modules.gaussian_policy import make_gaussian_actor, make_value_network
from sbrl.modules.lagrange import LagrangeMultiplier
from sbrl.objectives import BarrierLoss, SDEModelLoss, SoftBarrierPolicyLoss
from sbrl.objectives.focops import FOCOPSLoss
from sbrl.objectives.ppo_lagrangian import PPOLagrangianLoss
from sbrl.replay import AccumulatingReplay
from sbrl.selection import SELECTION_RULES, PolicySelection
from sbrl.soft_barrier_stepper import PhaseSizes, SoftBarrierStepper, derived_seed


def _positive_int(path: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{path}={value!r} is invalid: expected an integer >= 1; fix it in the config or on the command line ({path}=...).")


def _check_kwargs(path: str, mapping, target) -> None:
    """Every key of ``mapping`` must be a keyword of ``target`` (caught before training, not at its end)."""
    accepted = [p for p in inspect.signature(target).parameters if p not in ("self", "args", "kwargs")]
    unknown = sorted(set(mapping) - set(accepted))
    if unknown:
        raise ValueError(f"{path} has unknown key(s) {unknown}; {target.__name__} accepts: {', '.join(accepted)}.")


def check_train_config(cfg: DictConfig) -> None:
    """Reject impossible values of a ``sbrl-train`` config before anything is built or trained.

    Example:
        >>> cfg = OmegaConf.create({"env": {"real": {"name": "pendulum"}}})
        >>> check_train_config(cfg)
        Traceback (most recent call last):
        ...
        ValueError: env.real.name='pendulum' is unknown; choose one of sde2d, cartpole, rocket, quadrotor (env=<name>).
    """
    name = cfg.env.real.name
    if name not in SYSTEMS:
        raise ValueError(f"env.real.name={name!r} is unknown; choose one of {', '.join(SYSTEMS)} (env=<name>).")
    if not isinstance(cfg.seed, int) or isinstance(cfg.seed, bool) or cfg.seed < 0:
        raise ValueError(f"seed={cfg.seed!r} is invalid: expected an integer >= 0.")
    try:
        torch.device(cfg.device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device={cfg.device!r} is invalid: expected a torch device such as 'cpu' or 'cuda:0' ({err}).") from None
    if not isinstance(cfg.bound.model_steps, int) or cfg.bound.model_steps < 0:
        raise ValueError(f"bound.model_steps={cfg.bound.model_steps!r} is invalid: expected an integer >= 0 (0: no final refit).")
    for path in ("env.real.batch_size", "evaluation.every", "evaluation.episodes", "final.episodes",
                 "bound.steps", "bound.episodes", "bound.batch_size", "checkpoint.every"):
        _positive_int(path, OmegaConf.select(cfg, path))
    algorithm = ALGORITHMS.get(cfg.algo.name)
    if algorithm is None:
        raise ValueError(f"algo.name={cfg.algo.name!r} is unknown; choose one of {', '.join(ALGORITHMS)} (algo=<name>).")
    where, iterations = algorithm.iterations(cfg)
    _positive_int(where, iterations)
    if cfg.evaluation.every > iterations:
        raise ValueError(
            f"evaluation.every={cfg.evaluation.every} is larger than {where}={iterations}: the run would "
            "never be evaluated; lower evaluation.every."
        )
    if cfg.selection.rule not in SELECTION_RULES:
        raise ValueError(f"selection.rule={cfg.selection.rule!r} is unknown; choose one of {SELECTION_RULES}.")
    if not 0 <= cfg.selection.min_safe_rate <= 1:
        raise ValueError(f"selection.min_safe_rate={cfg.selection.min_safe_rate!r} is invalid: expected a number in [0, 1].")
    algorithm.check(cfg)


def make_real_env(cfg: DictConfig, batch_size=None):
    """The real env of ``cfg.env.real`` (an ``sbrl_safe_control`` config), optionally at another batch size."""
    node = cfg.env.real if batch_size is None else OmegaConf.merge(cfg.env.real, {"batch_size": batch_size})
    return instantiate(node)


def make_logger(cfg: DictConfig, run_dir: Path):
    """The TorchRL logger of ``cfg.logger`` (TorchRL's ``csv`` config by default) writing under ``run_dir / "logs"``.

    ``logger=tensorboard`` and ``logger=wandb`` select TorchRL's other logger configs (their
    packages must be installed); ``logger=none`` logs nowhere.
    """
    if cfg.logger.get("_target_") is None:
        return None
    node = OmegaConf.to_container(cfg.logger, resolve=True)
    for key in ("log_dir", "save_dir"):
        if key in node:
            node[key] = str(run_dir / "logs")
    return instantiate(node)


def exploration_policy(policy, action_spec, std_fraction: float):
    """The collector's policy: ``policy`` plus Gaussian action noise of ``std_fraction`` of the action half-range (clamped to the bounds)."""
    if not 0 <= std_fraction < float("inf"):
        raise ValueError(f"algo.exploration_std={std_fraction!r} is invalid: expected a number >= 0 (a fraction of the action half-range).")
    if std_fraction == 0:
        return policy
    half_range = float(((action_spec.space.high - action_spec.space.low) / 2).mean())
    sigma = std_fraction * half_range
    noise = AdditiveGaussianModule(action_spec, sigma_init=sigma, sigma_end=sigma, annealing_num_steps=1, device=action_spec.device)
    return TensorDictSequential(policy, noise)


class ProgressDescription(TrainerHookBase):
    """Show the latest s_e (training-time evaluation) and eta (barrier on S0; a baseline's multiplier) in the tqdm bar."""

    def __init__(self, evaluation: SafetyEvaluationHook, eta: Callable[[], float | None], label: str = "eta"):
        self.evaluation, self.eta, self.label = evaluation, eta, label

    def __call__(self, batch=None) -> dict:
        out = {"log_pbar": True}
        if self.evaluation.last is not None:
            out["s_e"] = self.evaluation.last.safe_rate
        eta = self.eta()
        if eta is not None:
            out[self.label] = eta
        return out

    def register(self, trainer, name: str = "progress_description") -> None:
        trainer.register_op("post_steps_log", self)


@dataclass
class TrainingRun:
    """What an algorithm's builder returns: the trainer and what the report needs."""

    trainer: Trainer
    real_env: object
    policy: object
    evaluation: SafetyEvaluationHook
    selection: PolicySelection
    checkpoint: CheckpointHook
    frames_per_batch: int
    total_frames: int
    barrier: object = None
    model_env: object = None
    barrier_loss_kwargs: dict = field(default_factory=dict)
    model_loss: object = None
    replay: object = None


def _collector(cfg: DictConfig, real_env, policy, frames_per_batch: int, total_frames: int, iteration: Callable[[], int]) -> Collector:
    def reseed() -> None:
        # iteration k's real data depends on (seed, k) and the policy only, so a resumed run collects
        # exactly what the uninterrupted one did
        k = iteration()
        real_env.set_seed(derived_seed(cfg.seed, k, 3))
        torch.manual_seed(derived_seed(cfg.seed, k, 4))

    return Collector(
        real_env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
        reset_at_each_iter=True, pre_collect_hook=reseed, auto_register_policy_transforms=False,
    )


def stock_trainer(cfg: DictConfig, collector, loss, stepper, total_frames: int, run_dir: Path) -> Trainer:
    """TorchRL's ``Trainer``: one optimisation step (the stepper's) per collected batch, every value logged."""
    return Trainer(
        collector=collector, total_frames=total_frames, frame_skip=1, optim_steps_per_batch=1,
        loss_module=loss, optimization_stepper=stepper, logger=make_logger(cfg, run_dir),
        progress_bar=cfg.progress, log_interval=0, save_trainer_file=None,
    )


def attach_common_hooks(cfg, trainer, collector, real_env, policy, barrier, replay, run_dir: Path, extra, eta, eta_label: str = "eta") -> tuple:
    """Replay buffer (if any), weight sync, evaluation, selection, progress and checkpoint hooks, in this order."""
    if replay is not None:
        replay.register(trainer)
    UpdateWeights(collector, 1).register(trainer)
    evaluation = SafetyEvaluationHook(real_env, policy, interval=cfg.evaluation.every, episodes=cfg.evaluation.episodes, seed=derived_seed(cfg.seed, 5))
    evaluation.register(trainer)
    selection = PolicySelection(evaluation, policy, barrier if barrier is not None else torch.nn.Module(), cfg.selection.rule, cfg.selection.min_safe_rate)
    selection.register(trainer)
    ProgressDescription(evaluation, eta, eta_label).register(trainer)
    checkpoint = CheckpointHook(run_dir / cfg.checkpoint.file, cfg.checkpoint.every, extra=extra)
    checkpoint.register(trainer)
    return evaluation, selection, checkpoint


class SoftBarrierAlgorithm:
    """Builder of the soft-barrier method's run (``algo=soft_barrier``)."""

    @staticmethod
    def iterations(cfg: DictConfig) -> tuple[str, int]:
        return "env.iterations", cfg.env.iterations

    @staticmethod
    def check(cfg: DictConfig) -> None:
        PhaseSizes(**cfg.env.loop)
        for key in ("model_hidden", "model_depth", "barrier_hidden", "policy_hidden"):
            _positive_int(f"env.networks.{key}", cfg.env.networks[key])
        if cfg.algo.expectation.rule not in ("quadrature", "monte_carlo"):
            raise ValueError(f"algo.expectation.rule={cfg.algo.expectation.rule!r} is unknown; choose quadrature or monte_carlo.")
        barrier_kwargs = {k: v for k, v in cfg.algo.barrier.items() if k != "pin_unsafe"}
        _check_kwargs("algo.barrier", barrier_kwargs, BarrierLoss)
        _check_kwargs("bound.loss", cfg.bound.loss, BarrierLoss)
        _check_kwargs("algo.policy", cfg.algo.policy, SoftBarrierPolicyLoss)
        _check_kwargs("algo.expectation", cfg.algo.expectation, GaussianExpectation)
        if not 0 <= cfg.bound.state_space_share <= 1:
            raise ValueError(f"bound.state_space_share={cfg.bound.state_space_share!r} is invalid: expected a number in [0, 1].")

    @staticmethod
    def build(cfg: DictConfig, run_dir: Path, done_frames: int, extra) -> TrainingRun:
        net, algo = cfg.env.networks, cfg.algo
        torch.manual_seed(derived_seed(cfg.seed, 7))  # the networks' initial weights
        real = make_real_env(cfg)
        device = real.device
        system = real.system
        sde = NeuralSDE(system.state_dim, system.action_dim, hidden=net.model_hidden, depth=net.model_depth).to(device)
        model_env = SDEModelEnv.from_env(real, sde, batch_size=None, device=device, seed=derived_seed(cfg.seed, 6))
        policy = DeterministicPolicy.from_env(real, hidden=net.policy_hidden, depth=net.policy_depth).to(device)
        barrier = SoftBarrier.from_spec(
            real.safety_spec, pin_unsafe=algo.barrier.pin_unsafe, hidden=net.barrier_hidden, depth=net.barrier_depth
        ).to(device)
        expectation = GaussianExpectation(**algo.expectation)
        barrier_kwargs = {k: v for k, v in algo.barrier.items() if k != "pin_unsafe"}
        barrier_loss = BarrierLoss(barrier, model_env, policy, expectation=expectation, seed=derived_seed(cfg.seed, 8), **barrier_kwargs)
        policy_loss = SoftBarrierPolicyLoss(policy, barrier, model_env, expectation=expectation, **algo.policy)
        sizes = PhaseSizes(**cfg.env.loop)
        frames_per_batch = int(real.batch_size.numel()) * int(real.horizon)
        total_frames = frames_per_batch * cfg.env.iterations
        replay = AccumulatingReplay(total_frames, device=device)
        model_loss = SDEModelLoss(sde, dt=model_env.dt)
        stepper = SoftBarrierStepper(model_loss, barrier_loss, policy_loss, replay.buffer, sizes, seed=cfg.seed)
        collector = _collector(
            cfg, real, exploration_policy(policy, real.action_spec, algo.exploration_std),
            frames_per_batch, max(total_frames - done_frames, frames_per_batch), lambda: stepper.iteration,
        )
        trainer = stock_trainer(cfg, collector, policy_loss, stepper, total_frames, run_dir)
        def eta():
            history = trainer._log_dict.get("barrier/eta_hat")
            return history[-1] if history else None

        evaluation, selection, checkpoint = attach_common_hooks(cfg, trainer, collector, real, policy, barrier, replay, run_dir, extra, eta)
        return TrainingRun(
            trainer=trainer, real_env=real, policy=policy, evaluation=evaluation, selection=selection, checkpoint=checkpoint,
            frames_per_batch=frames_per_batch, total_frames=total_frames, barrier=barrier, model_env=model_env,
            barrier_loss_kwargs=dict(barrier_kwargs, expectation=expectation), model_loss=model_loss, replay=replay,
        )


class CMDPAlgorithm:
    """Builder of a CMDP baseline's run (``algo=ppo_lag`` or ``algo=focops``), on the same trainer and hooks."""

    @staticmethod
    def iterations(cfg: DictConfig) -> tuple[str, int]:
        return "algo.iterations", cfg.algo.iterations

    @staticmethod
    def check(cfg: DictConfig) -> None:
        algo = cfg.algo
        _positive_int("algo.num_envs", algo.num_envs)
        for key in ("hidden", "depth"):
            _positive_int(f"algo.networks.{key}", algo.networks[key])
        Constraint(**algo.constraint)
        PPOSizes(**algo.ppo)
        _check_kwargs("algo.multiplier", algo.multiplier, LagrangeMultiplier)
        _check_kwargs("algo.loss", algo.loss, FOCOPSLoss if algo.name == "focops" else PPOLagrangianLoss)

    @staticmethod
    def build(cfg: DictConfig, run_dir: Path, done_frames: int, extra) -> TrainingRun:
        algo = cfg.algo
        torch.manual_seed(derived_seed(cfg.seed, 7))
        real = make_real_env(cfg, batch_size=algo.num_envs)
        device = real.device
        actor = make_gaussian_actor(real, algo.networks.hidden, algo.networks.depth, algo.networks.init_scale).to(device)
        critic = make_value_network(real, algo.networks.hidden, algo.networks.depth).to(device)
        cost_critic = make_value_network(real, algo.networks.hidden, algo.networks.depth, out_key="cost_value").to(device)
        constraint = Constraint(**algo.constraint)
        multiplier = LagrangeMultiplier(limit=constraint.limit, **algo.multiplier)
        loss_cls = FOCOPSLoss if algo.name == "focops" else PPOLagrangianLoss
        loss = loss_cls(actor, critic, cost_critic, multiplier, **algo.loss)
        stepper = CMDPStepper(loss, actor, critic, cost_critic, constraint, PPOSizes(**algo.ppo), seed=cfg.seed)
        frames_per_batch = int(real.batch_size.numel()) * int(real.horizon)
        total_frames = frames_per_batch * algo.iterations
        collector = _collector(cfg, real, actor, frames_per_batch, max(total_frames - done_frames, frames_per_batch), lambda: stepper.iteration)
        trainer = stock_trainer(cfg, collector, loss, stepper, total_frames, run_dir)

        def multiplier_value():
            return multiplier.value

        evaluation, selection, checkpoint = attach_common_hooks(
            cfg, trainer, collector, real, actor, None, None, run_dir, extra, multiplier_value, eta_label="multiplier"
        )
        return TrainingRun(
            trainer=trainer, real_env=real, policy=actor, evaluation=evaluation, selection=selection, checkpoint=checkpoint,
            frames_per_batch=frames_per_batch, total_frames=total_frames,
        )


ALGORITHMS: dict = {"soft_barrier": SoftBarrierAlgorithm, "ppo_lag": CMDPAlgorithm, "focops": CMDPAlgorithm}


def finite(value: float) -> float | None:
    """``value`` for JSON, ``None`` if it is not finite."""
    return float(value) if math.isfinite(float(value)) else None
