"""A finished ``sbrl-train`` run, loaded back: its env and its selected policy, ready for ``env.rollout``.

A run directory holds ``metrics.json`` (with the resolved config under ``config``) and
``policy.pt``: the selected policy's ``state_dict`` under ``"policy"`` and, for the soft barrier,
the loop barrier's under ``"barrier"`` (``None`` otherwise), written atomically and loaded with
``weights_only=True``.

Example (the run directory of any ``sbrl-train`` run)::

    from sbrl.runs import load_env, load_policy
    env, policy = load_env(run_dir, batch_size=500, seed=1), load_policy(run_dir)
    td = env.rollout(env.horizon, policy, break_when_any_done=False)
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from sbrl.configs import register_configs
from sbrl.train import POLICY_FILE
from sbrl.trainers.algorithms import ALGORITHMS
from sbrl.trainers.algorithms.common import make_real_env
from sbrl.trainers.checkpointing import load_checkpoint


def run_config(run_dir) -> DictConfig:
    """The resolved config of the run in ``run_dir`` (its ``metrics.json``'s ``config``)."""
    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r} does not exist: give the directory of a finished sbrl-train run (it holds metrics.json).")
    config = json.loads(path.read_text()).get("config")
    if not isinstance(config, dict):
        raise ValueError(f"{str(path)!r} has no 'config' section; it was not written by sbrl-train.")
    register_configs()
    return OmegaConf.create(config)


def load_env(run_dir, batch_size=None, seed: int | None = None, device: str | None = None):
    """The real env the run in ``run_dir`` trained on (its system and overrides), with ``batch_size`` copies and ``seed``.

    A system of your own must be importable as it was for the run (its module on ``PYTHONPATH``).
    """
    return _real_env(run_config(run_dir), batch_size, seed, device)


def _real_env(cfg: DictConfig, batch_size=None, seed: int | None = None, device: str | None = None):
    node = {"batch_size": batch_size, "seed": seed, **({"device": device} if device is not None else {})}
    return make_real_env(OmegaConf.merge(cfg, {"env": {"real": node}}))


def load_policy(run_dir, device: str | None = None):
    """The run's selected policy as a TorchRL module (``observation -> action``), in evaluation mode.

    Built as the run's algorithm builds it (:meth:`make_policy` of ``sbrl.trainers.algorithms``) on
    the run's env, then loaded from ``policy.pt``; for the baselines the actor acts by its mean
    under TorchRL's deterministic exploration mode, as the evaluator runs it.
    """
    cfg = run_config(run_dir)
    path = Path(run_dir) / POLICY_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r} does not exist; runs of sbrl before policy.pt keep the policy only in checkpoint.pt.")
    env = _real_env(cfg, device=device)
    policy = ALGORITHMS[cfg.algo.name].make_policy(cfg, env).to(env.device)
    state = load_checkpoint(path)["policy"]
    policy.load_state_dict({k: v.to(env.device) if isinstance(v, torch.Tensor) else v for k, v in state.items()})
    return policy.eval()
