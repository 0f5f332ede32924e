"""What every algorithm of ``sbrl-train`` builds the same way: real env, logger, collector, trainer, hooks.

Like TorchRL's ``sota-implementations/*/utils.py``: each factory turns one section of the resolved
Hydra config (``conf/train.yaml`` with its ``env``, ``algo`` and ``logger`` groups) into objects.
An algorithm (:mod:`sbrl.trainers.algorithms`) checks its own section, builds its networks, losses
and stepper, and returns a :class:`TrainingRun` whose ``trainer`` is a stock TorchRL
:class:`~torchrl.trainers.Trainer` with the hooks of :func:`attach_common_hooks`; the run also
says how the selected policy is measured at the end (:meth:`TrainingRun.final_measurement`) and
drawn (:meth:`TrainingRun.plots`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.modules import AdditiveGaussianModule
from torchrl.trainers import Trainer, TrainerHookBase, UpdateWeights

from sbrl._validation import check_positive_int
from sbrl.control import BodyFrameFeatures
from sbrl.evaluation import ImaginedEvaluationHook, SafetyEvaluation, SafetyEvaluationHook
from sbrl.plotting import plot_curves, plot_series, plot_trajectories, save_figure
from sbrl.trainers.accounting import PhaseClock, TrainingSafetyHook
from sbrl.trainers.checkpointing import CheckpointHook
from sbrl.trainers.common import SeedStream, derived_seed
from sbrl.trainers.selection import PolicySelection
from sbrl.trainers.trainer_state import log_history, resume_progress_bar


def positive_int(path: str, value) -> None:
    """Reject ``value`` at config path ``path`` unless it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{path}={value!r} is invalid: expected an integer >= 1; fix it in the config or on the command line ({path}=...).")


INPUT_FEATURES = ("state", "body_frame")


def check_input_features(path: str, value: str) -> None:
    """``value`` must name one of :data:`INPUT_FEATURES` (the networks' inputs)."""
    if value not in INPUT_FEATURES:
        raise ValueError(
            f"{path}={value!r} is unknown; choose state (the raw state) "
            "or body_frame (rigid bodies: position, velocity and gravity also in the body frame)."
        )


def make_input_features(value: str, system):
    """The networks' input map of ``value``: ``None`` (the raw state) or :class:`~sbrl.control.BodyFrameFeatures` of ``system``."""
    return BodyFrameFeatures(system) if value == "body_frame" else None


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


def make_collector(cfg: DictConfig, real_env, policy, frames_per_batch: int, total_frames: int, first_batch: int = 0,
                   init_random_frames: int = 0) -> Collector:
    """One TorchRL ``Collector`` for the run, reseeding the real env and torch from ``(seed, k)`` before batch ``k``.

    ``k`` counts the run's real batches, from ``first_batch`` (the batches a resumed run has already
    collected). Its first ``init_random_frames`` frames take uniformly random actions from the env's
    action spec (TorchRL's ``init_random_frames``) instead of the policy's. The batch count, not the
    optimiser's iteration, seeds them: TorchRL's ``Trainer`` runs no optimisation step until the
    random frames are in, so an iteration count stands still over them and would seed every random
    batch alike.
    """
    check_positive_int("frames_per_batch", frames_per_batch)
    if not isinstance(first_batch, int) or first_batch < 0:
        raise ValueError(f"first_batch={first_batch!r} is invalid: expected the number of batches already collected (an integer >= 0).")
    batches = itertools.count(first_batch)

    def reseed() -> None:
        # batch k's real data depends on (seed, k) and the policy only, so a resumed run collects
        # exactly what the uninterrupted one did
        k = next(batches)
        real_env.set_seed(derived_seed(cfg.seed, k, SeedStream.COLLECTION_ENV))
        torch.manual_seed(derived_seed(cfg.seed, k, SeedStream.COLLECTION_TORCH))

    return Collector(
        real_env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
        reset_at_each_iter=True, pre_collect_hook=reseed, auto_register_policy_transforms=False,
        init_random_frames=init_random_frames or None,
    )


def stock_trainer(cfg: DictConfig, collector, loss, stepper, total_frames: int, run_dir: Path) -> Trainer:
    """TorchRL's ``Trainer``: one optimisation step (the stepper's) per collected batch, every value logged; its bar resumes where a checkpoint left off."""
    trainer = Trainer(
        collector=collector, total_frames=total_frames, frame_skip=1, optim_steps_per_batch=1,
        loss_module=loss, optimization_stepper=stepper, logger=make_logger(cfg, run_dir),
        progress_bar=cfg.progress, log_interval=0, save_trainer_file=None,
    )
    trainer.register_op("setup", resume_progress_bar, trainer=trainer)
    return trainer


@dataclass
class CommonHooks:
    """The hooks every algorithm's trainer carries (see :func:`attach_common_hooks`)."""

    evaluation: SafetyEvaluationHook
    selection: PolicySelection
    checkpoint: CheckpointHook
    training_safety: TrainingSafetyHook
    clock: PhaseClock


def attach_common_hooks(
    cfg, trainer, collector, real_env, policy, barrier, replay, run_dir: Path, extra, eta, eta_label: str = "eta",
    diagnostics=(), clock: PhaseClock | None = None, imagined: ImaginedEvaluationHook | None = None,
) -> CommonHooks:
    """Phase clock, training safety, replay buffer (if any), weight sync, evaluation, the algorithm's ``diagnostics``
    hooks, selection, progress and checkpoint hooks, in this order (the clock's end-of-iteration mark last).

    ``selection.rule=imagined`` (and ``imagined_last_model``) compares the evaluations of ``imagined`` (the algorithm's
    :class:`~sbrl.evaluation.ImaginedEvaluationHook`, registered before the selection); an
    algorithm without a model has none, and its rule falls back to ``last`` (which also spends no
    real episode), as ``metrics.json``'s ``selection.rule`` then says."""
    clock = PhaseClock() if clock is None else clock
    clock.register(trainer)
    training_safety = TrainingSafetyHook()
    training_safety.register(trainer)
    if replay is not None:
        replay.register(trainer)
    UpdateWeights(collector, 1).register(trainer)
    evaluation = SafetyEvaluationHook(
        real_env, policy, interval=cfg.evaluation.every, episodes=cfg.evaluation.episodes,
        seed=derived_seed(cfg.seed, SeedStream.EVALUATION), clock=clock,
    )
    evaluation.register(trainer)
    for hook in diagnostics:
        hook.clock = clock
        hook.register(trainer)
    rule, compared = cfg.selection.rule, evaluation
    if rule in ("imagined", "imagined_last_model"):
        if imagined is None:
            rule = "last"
        else:
            imagined.clock = clock
            imagined.register(trainer)
            compared = imagined
    selection = PolicySelection(compared, policy, barrier if barrier is not None else torch.nn.Module(), rule, cfg.selection.min_safe_rate)
    selection.register(trainer)
    ProgressDescription(evaluation, eta, eta_label).register(trainer)
    checkpoint = CheckpointHook(run_dir / cfg.checkpoint.file, cfg.checkpoint.every, extra=extra)
    checkpoint.register(trainer)
    clock.register_last(trainer)
    return CommonHooks(evaluation, selection, checkpoint, training_safety, clock)


def finite(value: float) -> float | None:
    """``value`` for JSON, ``None`` if it is not finite."""
    return float(value) if math.isfinite(float(value)) else None


@dataclass
class TrainingRun:
    """What an algorithm's builder returns: the trainer, what the final measurement needs, and how it measures.

    :meth:`final_measurement` adds the algorithm's own metrics (the soft barrier's bound) to those
    every run reports; :meth:`plots` draws the run's pictures. Both run after the selected policy
    has been restored and measured on fresh seeds.
    """

    trainer: Trainer
    real_env: object
    policy: object
    hooks: CommonHooks
    frames_per_batch: int
    total_frames: int

    @property
    def evaluation(self) -> SafetyEvaluationHook:
        return self.hooks.evaluation

    @property
    def selection(self) -> PolicySelection:
        return self.hooks.selection

    @property
    def checkpoint(self) -> CheckpointHook:
        return self.hooks.checkpoint

    curves = ("eval/safe_rate", "eval/return_mean", "train/unsafe_episodes", "imagined/safe_rate", "imagined/return_mean")

    def final_measurement(self, cfg: DictConfig, evaluation: SafetyEvaluation) -> dict:
        """The algorithm's metrics of the selected policy, beside s_e and J (none here)."""
        return {}

    def imagined_states(self) -> torch.Tensor | None:
        """Imagined trajectories ``(n, T + 1, d)`` to draw beside the real ones (none without a model)."""
        return None

    def plots(self, cfg: DictConfig, run_dir: Path, states: torch.Tensor, unsafe: torch.Tensor) -> list[Path]:
        """``trajectories.png`` (real, and imagined where there is a model, Su drawn) and ``curves.png``."""
        return [p for p in (self.trajectories_plot(cfg, run_dir, states, unsafe), self.curves_plot(run_dir)) if p is not None]

    def trajectories_plot(self, cfg: DictConfig, run_dir: Path, states: torch.Tensor, unsafe: torch.Tensor) -> Path:
        system = self.real_env.system
        spec, names = system.safety_spec, list(system.state_names[:2])
        imagined = self.imagined_states()
        panels = 1 if imagined is None else 2
        fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.8), squeeze=False)
        title = f"real, {cfg.env.real.name}, {cfg.algo.name}: safe {100 * (1 - unsafe.float().mean()):.1f}%"
        runs = [(axes[0][0], states, unsafe, title)]
        if imagined is not None:
            runs.append((axes[0][1], imagined, torch.zeros(imagined.shape[0], dtype=torch.bool), "imagined (model)"))
        for ax, trajectories, flags, label in runs:
            if system.state_dim == 1:  # one coordinate: against the step
                plot_series(ax, trajectories[..., 0], flags, names[0], title=label)
            else:
                plot_trajectories(ax, trajectories, flags, spec.unsafe_set, names=names, title=label)
        return save_figure(fig, run_dir / "trajectories.png")

    def curves_plot(self, run_dir: Path) -> Path | None:
        return plot_curves(log_history(self.trainer), self.curves, run_dir / "curves.png")
