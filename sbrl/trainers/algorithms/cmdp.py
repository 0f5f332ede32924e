"""``algo=ppo_lag``, ``algo=focops`` and ``algo=ppo``: the CMDP baselines and unconstrained PPO on the same stock TorchRL trainer and hooks."""

from __future__ import annotations

import inspect
from pathlib import Path

import torch
from omegaconf import DictConfig

from sbrl.modules.gaussian_policy import make_gaussian_actor, make_value_network
from sbrl.modules.lagrange import LagrangeMultiplier
from sbrl.objectives.focops import FOCOPSLoss
from sbrl.objectives.ppo_lagrangian import PPOLagrangianLoss
from sbrl.trainers.algorithms.common import (
    TrainingRun, attach_common_hooks, check_input_features, make_collector, make_input_features, make_real_env, positive_int, stock_trainer,
)
from sbrl.trainers.cmdp_stepper import CMDPStepper, Constraint, PPOSizes
from sbrl.trainers.accounting import PhaseClock
from sbrl.trainers.common import SeedStream, derived_seed

LOSSES = {"ppo_lag": PPOLagrangianLoss, "focops": FOCOPSLoss, "ppo": PPOLagrangianLoss}  # ppo: the multiplier fixed at 0


def check_kwargs(path: str, mapping, target) -> None:
    """Every key of ``mapping`` must be a keyword of ``target`` (caught before training, not at its end)."""
    accepted = [p for p in inspect.signature(target).parameters if p not in ("self", "args", "kwargs")]
    unknown = sorted(set(mapping) - set(accepted))
    if unknown:
        raise ValueError(f"{path} has unknown key(s) {unknown}; {target.__name__} accepts: {', '.join(accepted)}.")


class CMDPAlgorithm:
    """Builder of a CMDP baseline's run (``algo=ppo_lag`` or ``algo=focops``), on the same trainer and hooks."""

    @staticmethod
    def iterations(cfg: DictConfig) -> tuple[str, int]:
        return "algo.iterations", cfg.algo.iterations

    @staticmethod
    def check(cfg: DictConfig) -> None:
        algo = cfg.algo
        positive_int("algo.num_envs", algo.num_envs)
        for key in ("hidden", "depth"):
            positive_int(f"algo.networks.{key}", algo.networks[key])
        check_input_features("algo.networks.features", algo.networks.get("features", "state"))
        Constraint(**algo.constraint)
        PPOSizes(**algo.ppo)
        check_kwargs("algo.multiplier", algo.multiplier, LagrangeMultiplier)
        check_kwargs("algo.loss", algo.loss, LOSSES[algo.name])

    @staticmethod
    def make_policy(cfg: DictConfig, real):
        """The run's actor (a TanhNormal ``ProbabilisticActor``, its mean in deterministic mode) for the env ``real``, freshly initialised."""
        nets = cfg.algo.networks
        features = make_input_features(nets.get("features", "state"), real.system)
        return make_gaussian_actor(real, nets.hidden, nets.depth, nets.init_scale, features=features)

    @staticmethod
    def build(cfg: DictConfig, run_dir: Path, done_frames: int, extra) -> TrainingRun:
        algo = cfg.algo
        torch.manual_seed(derived_seed(cfg.seed, SeedStream.NETWORKS))
        real = make_real_env(cfg, batch_size=algo.num_envs)
        device = real.device
        nets = algo.networks
        features = lambda: make_input_features(nets.get("features", "state"), real.system)  # noqa: E731  (one map per network)
        actor = CMDPAlgorithm.make_policy(cfg, real).to(device)
        critic = make_value_network(real, nets.hidden, nets.depth, features=features()).to(device)
        cost_critic = make_value_network(real, nets.hidden, nets.depth, out_key="cost_value", features=features()).to(device)
        constraint = Constraint(**algo.constraint)
        multiplier = LagrangeMultiplier(limit=constraint.limit, **algo.multiplier)
        loss = LOSSES[algo.name](actor, critic, cost_critic, multiplier, **algo.loss)
        clock = PhaseClock()
        stepper = CMDPStepper(loss, actor, critic, cost_critic, constraint, PPOSizes(**algo.ppo), seed=cfg.seed, clock=clock)
        frames_per_batch = int(real.batch_size.numel()) * int(real.horizon)
        total_frames = frames_per_batch * algo.iterations
        collector = make_collector(cfg, real, actor, frames_per_batch, max(total_frames - done_frames, frames_per_batch), done_frames // frames_per_batch)
        trainer = stock_trainer(cfg, collector, loss, stepper, total_frames, run_dir)
        hooks = attach_common_hooks(
            cfg, trainer, collector, real, actor, None, None, run_dir, extra, lambda: multiplier.value, eta_label="multiplier", clock=clock,
        )
        return TrainingRun(
            trainer=trainer, real_env=real, policy=actor, hooks=hooks,
            frames_per_batch=frames_per_batch, total_frames=total_frames,
        )
