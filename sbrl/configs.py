"""sbrl's pieces as Hydra structured configs in TorchRL's config system.

TorchRL 0.14 registers dataclass configs for envs, collectors, losses, loggers and trainers in
Hydra's ``ConfigStore`` (:mod:`torchrl.trainers.algorithms.configs`). :func:`register_configs`
adds sbrl's to the same groups, built on TorchRL's base classes, so that a user's config can put
an sbrl env next to TorchRL's collector config:

* group ``env``, name ``sbrl_safe_control``: :class:`SafeControlEnvConfig` (:func:`make_env`);
* group ``loss``, names ``sbrl_sde_model``, ``sbrl_barrier``, ``sbrl_soft_barrier_policy``:
  the three losses of the method, as partial configs that take their networks at instantiation.

``sbrl-train``'s own ``conf/env/*.yaml`` files build their real env from ``sbrl_safe_control``.

Example:
    >>> from hydra.utils import instantiate
    >>> from omegaconf import OmegaConf
    >>> register_configs()
    >>> cfg = OmegaConf.merge(OmegaConf.structured(SafeControlEnvConfig), {"name": "rocket", "batch_size": 4})
    >>> instantiate(cfg).batch_size
    torch.Size([4])
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from torchrl.trainers.algorithms.configs.envs import EnvConfig
from torchrl.trainers.algorithms.configs.objectives import LossConfig

from sbrl.envs import make


def make_env(name: str, batch_size=None, device: str = "cpu", seed: int | None = None, process_noise: bool = True, overrides: dict | None = None):
    """:func:`sbrl.envs.make` with the system's constructor overrides as one mapping (a config node)."""
    return make(name, batch_size=batch_size, device=device, seed=seed, process_noise=process_noise, **dict(overrides or {}))


@dataclass
class SafeControlEnvConfig(EnvConfig):
    """A batched sbrl system (:func:`sbrl.envs.make`): ``name``, copies, device, seed, noise switch, overrides."""

    name: str = "sde2d"
    batch_size: Any = None
    device: str = "cpu"
    seed: Any = None
    process_noise: bool = True
    overrides: dict = field(default_factory=dict)
    _target_: str = "sbrl.configs.make_env"


@dataclass
class SDEModelLossConfig(LossConfig):
    """:class:`~sbrl.objectives.SDEModelLoss`; instantiate with ``sde=...``."""

    dt: float = 0.1
    _partial_: bool = True
    _target_: str = "sbrl.objectives.SDEModelLoss"


@dataclass
class BarrierLossConfig(LossConfig):
    """:class:`~sbrl.objectives.BarrierLoss`; instantiate with ``barrier=..., model_env=..., policy=...``."""

    initial_weight: float = 1.0
    unsafe_weight: float = 1.0
    lie_weight: float = 1.0
    lie_margin: float = 0.0
    lie_tolerance: float = 1e-4
    adaptive_lie_weight: bool = True
    lie_weight_growth: float = 1.02
    lie_weight_max: float = 1e4
    num_initial: int = 256
    num_unsafe: int = 256
    unsafe_loss: str = "log"
    seed: Any = None
    _partial_: bool = True
    _target_: str = "sbrl.objectives.BarrierLoss"


@dataclass
class SoftBarrierPolicyLossConfig(LossConfig):
    """:class:`~sbrl.objectives.SoftBarrierPolicyLoss`; instantiate with ``policy=..., barrier=..., model_env=...``."""

    eta_weight: float = 1.0
    lie_weight: float = 1.0
    lie_margin: float = 0.0
    return_scale: Any = None
    gamma: float = 1.0
    horizon: Any = None
    temperature: float = 50.0
    eta_penalty: str = "square"
    _partial_: bool = True
    _target_: str = "sbrl.objectives.SoftBarrierPolicyLoss"


def register_configs() -> None:
    """Store sbrl's configs in Hydra's ``ConfigStore`` beside TorchRL's, and the ``sbrl_mul`` resolver (idempotent).

    ``${sbrl_mul:a,b}`` is the product of two config values (the baselines' batch size is the soft
    barrier's trajectories per iteration times its iterations).
    """
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf
    from torchrl.trainers.algorithms.configs import _register_configs

    OmegaConf.register_new_resolver("sbrl_mul", lambda a, b: a * b, replace=True)
    _register_configs()
    store = ConfigStore.instance()
    store.store(group="env", name="sbrl_safe_control", node=SafeControlEnvConfig)
    store.store(group="loss", name="sbrl_sde_model", node=SDEModelLossConfig)
    store.store(group="loss", name="sbrl_barrier", node=BarrierLossConfig)
    store.store(group="loss", name="sbrl_soft_barrier_policy", node=SoftBarrierPolicyLossConfig)
