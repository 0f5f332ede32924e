"""What the benchmarks that replay a finished ``sbrl-train`` run share: its config, checked, and the rises of a series."""

from __future__ import annotations

import argparse
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from sbrl.train import CONFIG_DIR


def compose_run(overrides: list[str]) -> DictConfig:
    """``sbrl-train``'s config for a command line ``overrides`` (today's defaults, so a run written before a key existed still builds)."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=overrides)


def learned_soft_barrier_run(parser: argparse.ArgumentParser, run_dir: Path) -> tuple[list[str], DictConfig]:
    """The command line (``.hydra/overrides.yaml``) and config of the soft-barrier run with a learned model in ``run_dir``.

    Anything else (no overrides file, another algorithm or the known model, no checkpoint) ends
    the script through ``parser.error`` with what to pass instead.
    """
    overrides_file = run_dir / ".hydra" / "overrides.yaml"
    if not overrides_file.is_file():
        parser.error(f"{run_dir} holds no .hydra/overrides.yaml: pass the directory sbrl-train wrote (hydra.run.dir).")
    overrides = list(OmegaConf.load(overrides_file))
    cfg = compose_run(overrides)
    if cfg.algo.name != "soft_barrier" or cfg.algo.model != "learned":
        parser.error(f"{run_dir} is a {cfg.algo.name} run (model: {cfg.algo.get('model')}): this needs a soft-barrier run "
                     "with a learned model (algo.model=learned).")
    if not (run_dir / cfg.checkpoint.file).is_file():
        parser.error(f"{run_dir} holds no checkpoint ({cfg.checkpoint.file}); run or resume sbrl-train there first.")
    return overrides, cfg


def rises(series: list[float]) -> list[float]:
    """The increases between consecutive values of ``series``, in order."""
    return [b - a for a, b in zip(series, series[1:]) if b > a]
