"""``algo=reference``: the system's hand-written reference controller through the same app, with no training.

The run has the same trainer, hooks and final measurement as a learning run, but no batch is ever
collected: its policy is :func:`sbrl.control.reference_controller` from the start, so it uses no
real env steps and its row in ``sbrl-table`` is the bar a learned policy must clear.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig
from torchrl.trainers import OptimizationStepper

from sbrl.control import REFERENCE_CONTROLLERS, reference_controller
from sbrl.trainers.algorithms.common import TrainingRun, attach_common_hooks, make_collector, make_real_env, stock_trainer


class ReferenceAlgorithm:
    """Builder of the reference controller's run (``algo=reference``): nothing is trained, nothing collected."""

    @staticmethod
    def iterations(cfg: DictConfig) -> tuple[str, int]:
        return "the reference run's iterations", 1  # none runs; 1 keeps the evaluation schedule valid

    @staticmethod
    def check(cfg: DictConfig) -> None:
        if cfg.env.real.get("system") is not None or cfg.env.real.name not in REFERENCE_CONTROLLERS:
            raise ValueError(
                f"algo=reference has no controller for system {cfg.env.real.name!r}; there is one for "
                f"{', '.join(REFERENCE_CONTROLLERS)}."
            )

    @staticmethod
    def make_policy(cfg: DictConfig, real):
        """The system's reference controller for the env ``real`` (it has no weights to load)."""
        return reference_controller(real)

    @staticmethod
    def build(cfg: DictConfig, run_dir: Path, done_frames: int, extra) -> TrainingRun:
        real = make_real_env(cfg)
        policy = ReferenceAlgorithm.make_policy(cfg, real)
        frames_per_batch = int(real.batch_size.numel()) * int(real.horizon)
        collector = make_collector(cfg, real, policy, frames_per_batch, frames_per_batch)
        trainer = stock_trainer(cfg, collector, policy, _NoStepper(), frames_per_batch, run_dir)
        hooks = attach_common_hooks(cfg, trainer, collector, real, policy, None, None, run_dir, extra, lambda: None)
        hooks.selection.rule = "last"
        hooks.selection()  # the controller is the reported policy, chosen before any data
        return TrainingRun(trainer=trainer, real_env=real, policy=policy, hooks=hooks, frames_per_batch=frames_per_batch, total_frames=0)


class _NoStepper(OptimizationStepper):
    """An ``OptimizationStepper`` that is never stepped (the reference run collects nothing)."""

    def step(self, trainer, batch):  # pragma: no cover - the app never trains a reference run
        raise RuntimeError("the reference controller is not trained.")

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass
