"""sbrl's pieces as Hydra structured configs in TorchRL's config system, and the schema of ``sbrl-train``.

TorchRL 0.14 registers dataclass configs for envs, collectors, losses, loggers and trainers in
Hydra's ``ConfigStore`` (:mod:`torchrl.trainers.algorithms.configs`). :func:`register_configs`
adds sbrl's to the same groups, built on TorchRL's base classes, so that a user's config can put
an sbrl env next to TorchRL's collector config:

* group ``env``, name ``sbrl_safe_control``: :class:`SafeControlEnvConfig` (:func:`make_env`), a
  built-in system by name or a system of your own (``system``);
* group ``loss``, names ``sbrl_sde_model``, ``sbrl_barrier``, ``sbrl_soft_barrier_policy``: the
  three losses of the method, as partial configs that take their networks (and ``seed``,
  ``expectation``) at instantiation;
* group ``sbrl/schema``, name ``soft_barrier``: :class:`SoftBarrierAlgoConfig`, the schema and
  defaults of ``sbrl-train``'s ``algo=soft_barrier`` (``conf/algo/soft_barrier.yaml`` holds only
  what differs from it).

The loss configs are derived from the losses' own signatures (:func:`signature_config`), so their
defaults exist once, in the loss; a misspelt key is an error when the config is composed.

Example:
    >>> from hydra.utils import instantiate
    >>> from omegaconf import OmegaConf
    >>> register_configs()
    >>> cfg = OmegaConf.merge(OmegaConf.structured(SafeControlEnvConfig), {"name": "rocket", "batch_size": 4})
    >>> instantiate(cfg).batch_size
    torch.Size([4])
    >>> OmegaConf.structured(BarrierLossConfig).lie_weight_max
    10000.0
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.utils import get_class
from torchrl.trainers.algorithms.configs.envs import EnvConfig
from torchrl.trainers.algorithms.configs.objectives import LossConfig

from sbrl._validation import check_bool
from sbrl.envs import ControlSystem, SafeControlEnv, make
from sbrl.modules.expectation import GaussianExpectation
from sbrl.objectives import BarrierLoss, SDEModelLoss, SoftBarrierPolicyLoss
from sbrl.trainers.guide_phase import GuideConfig
from sbrl.trainers.soft_barrier_stepper import PhaseSizes


def make_env(
    name: str, batch_size=None, device: str = "cpu", seed: int | None = None, process_noise: bool = True,
    overrides: dict | None = None, system=None,
):
    """A batched sbrl env: the built-in system ``name`` (:func:`sbrl.envs.make`), or a system of your own.

    ``system`` is a :class:`~sbrl.envs.ControlSystem` (what Hydra builds from a node with a
    ``_target_``) or the import path of a ``ControlSystem`` subclass (``"mypkg.walls.Wall"``), built
    with ``overrides`` as its constructor arguments; ``name`` then only labels the runs.

    Example:
        >>> make_env("wall", batch_size=2, system="sbrl.envs.SDE2D", overrides={"noise": 0.1}).system.noise_std
        tensor([0.0000, 0.1000])
    """
    if system is None:
        return make(name, batch_size=batch_size, device=device, seed=seed, process_noise=process_noise, **dict(overrides or {}))
    system = resolve_system(system, overrides)
    return SafeControlEnv(system, batch_size=batch_size, device=device, seed=seed, process_noise=check_bool("process_noise", process_noise))


def system_class(system) -> type:
    """The ``ControlSystem`` subclass named by ``system``: an import path, a config node with ``_target_``, or an instance.

    Raises ``ValueError`` naming the path when it cannot be imported or is no ``ControlSystem``.
    """
    if isinstance(system, ControlSystem):
        return type(system)
    path = system.get("_target_") if hasattr(system, "get") else system
    if not isinstance(path, str):
        raise ValueError(f"env.real.system={system!r} is invalid: expected the import path of a ControlSystem subclass or a node with _target_.")
    try:
        cls = get_class(path)
    except Exception as err:  # hydra raises ImportError or ValueError, with the cause chained
        raise ValueError(f"env.real.system: cannot import {path!r} ({err}); is its module on PYTHONPATH?") from None
    if not (isinstance(cls, type) and issubclass(cls, ControlSystem)):
        raise ValueError(f"env.real.system: {path!r} is {cls!r}, not a subclass of sbrl.envs.ControlSystem.")
    return cls


def resolve_system(system, overrides: dict | None = None) -> ControlSystem:
    """A ``ControlSystem`` from an instance (``overrides`` must then be empty) or an import path (built with ``overrides``)."""
    if isinstance(system, ControlSystem):
        if overrides:
            raise ValueError(
                f"env.real.overrides={dict(overrides)!r} cannot be applied to a system built from its own node; "
                "put the constructor arguments in env.real.system."
            )
        return system
    return system_class(system)(**dict(overrides or {}))


MAKE_ENV = f"{make_env.__module__}.{make_env.__qualname__}"  # env.real's own factory; any other _target_ builds a user's env


@dataclass
class SafeControlEnvConfig(EnvConfig):
    """A batched sbrl system: ``name``, copies, device, seed, noise switch, overrides, and ``system`` for one of your own.

    ``system`` (default ``None``: the built-in system ``name``) is a ``ControlSystem`` node with a
    ``_target_`` (Hydra builds it) or the import path of a ``ControlSystem`` subclass (built with
    ``overrides``); see :func:`make_env`.
    """

    name: str = "sde2d"
    batch_size: Any = None
    device: str = "cpu"
    seed: Any = None
    process_noise: bool = True
    overrides: dict = field(default_factory=dict)
    system: Any = None
    _target_: str = MAKE_ENV


def signature_config(target, name: str, exclude: tuple[str, ...] = (), base=LossConfig, partial: bool = True) -> type:
    """A Hydra dataclass config of ``target``'s keyword arguments with their defaults, less ``exclude``.

    Arguments without a default (the networks) and those in ``exclude`` are left to instantiation;
    a field is typed by its default (``bool``, ``int``, ``float``, ``str``), ``Any`` otherwise.

    Example:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.structured(signature_config(GaussianExpectation, "ExpectationConfig", ("generator",), base=object))
        >>> cfg.rule, cfg.max_points, cfg._target_
        ('quadrature', 64, 'sbrl.modules.expectation.GaussianExpectation')
    """
    fields = []
    for param in inspect.signature(target).parameters.values():
        if param.name in exclude or param.default is inspect.Parameter.empty or param.kind is param.VAR_KEYWORD:
            continue
        default = param.default
        kind = type(default) if isinstance(default, (bool, int, float, str)) else Any
        if kind is int and isinstance(default, bool):
            kind = bool
        fields.append((param.name, kind, field(default=default)))
    fields.append(("_target_", str, field(default=f"{target.__module__}.{target.__qualname__}")))
    if partial:
        fields.append(("_partial_", bool, field(default=True)))
    bases = (base,) if base is not object else ()
    config = dataclasses.make_dataclass(name, fields, bases=bases)
    config.__module__ = __name__
    config.__doc__ = f":class:`{target.__module__}.{target.__qualname__}`'s keyword arguments as a Hydra config."
    return config


SDEModelLossConfig = signature_config(SDEModelLoss, "SDEModelLossConfig")
BarrierLossConfig = signature_config(BarrierLoss, "BarrierLossConfig", exclude=("expectation", "seed"))
SoftBarrierPolicyLossConfig = signature_config(SoftBarrierPolicyLoss, "SoftBarrierPolicyLossConfig", exclude=("expectation", "value_network"))
GaussianExpectationConfig = signature_config(GaussianExpectation, "GaussianExpectationConfig", exclude=("generator",), base=object, partial=False)


@dataclass
class SoftBarrierNetworks:
    """The soft barrier's network sizes (``algo.networks``) and the barrier's construction."""

    model_hidden: int = 128
    model_depth: int = 3
    # the model's normalised state is clamped here: standard deviations of its first data with
    # algo.loop.model_normalization=data, half-widths of S with state_space
    model_input_clip: float = 6.0
    model_members: int = 1          # > 1: a NeuralSDEEnsemble of that many members (algo.loop.model_member_sampling, model_pessimistic)
    # true: the system's kinematics (r_dot = v, the quaternion's turn; ControlSystem.kinematics) as the
    # model drift's prior, the networks learn the rest (NeuralSDE's drift_prior), and the model env
    # projects its states as the system does (the unit quaternion; SDEModelEnv's project); false: all learned
    model_kinematics: bool = False
    # true: with model_kinematics, the likelihood scores the step mean projected as the model env steps (the unit
    # quaternion; SDEModelLoss's project), so the drift need not learn the renormalisation; false: the plain step mean
    model_project_likelihood: bool = False
    # true: the model's networks read sin and cos of the system's angles (ControlSystem.angle_coordinates,
    # cartpole's theta) in place of the raw angle, so the model is periodic in them (NeuralSDE's angles)
    model_angle_features: bool = False
    # true: the model's drift is written in the system's body frame (ControlSystem.model_frame, the rocket's and the
    # quadrotor's: the velocity block turned by R(q), the networks also read v and gravity in body coordinates;
    # NeuralSDE's frame), so what the network learns of a body-frame force holds at attitudes it has not seen
    model_body_frame: bool = False
    # true (with model_body_frame): the networks read only the body rates and the frame's body-frame velocity and
    # gravity, not the position or the attitude, and the quaternion's drift is written in the body frame too
    # (RigidBodyFrame's invariant): the model is the same at every place and heading about gravity's axis
    model_frame_invariant: bool = False
    # true (with model_frame_invariant, model_kinematics and model_project_likelihood): the system's force and torque come
    # from actuators fixed to the body, affine in the action, without drag (RigidBodyFrame's body_fixed_actuators): the
    # drift is linear in the action, the body-frame gravity and the rates' products (Euler's equations), with no drift
    # network, and the noise the same everywhere; with algo.loop.model_linear_least_squares=true least squares solves it
    model_body_fixed_actuators: bool = False
    barrier_hidden: int = 64
    barrier_depth: int = 3
    barrier_pin_unsafe: bool = False  # True: B = 1 on Su by construction (lam_u = 1), see SoftBarrier
    policy_hidden: int = 64
    policy_depth: int = 2
    policy_features: str = "state"  # state | body_frame (rigid bodies: sbrl.control.BodyFrameFeatures)
    # a DeterministicPolicy state_dict (.pt) to start from instead of random weights: a pretrained or
    # distilled policy (benchmarks/cartpole_safe_swing.py --save-policy); null: random (the method)
    policy_init: Optional[str] = None
    value_hidden: int = 64          # the value of the bootstrapped policy phase (algo.loop.policy_bootstrap)
    value_depth: int = 2


@dataclass
class BoundConfig:
    """The final measurement's practical bound (``algo.bound``): Su dilated by Delta, a barrier retrained on it.

    ``model_steps`` first fits the model longer on the run's real data (0: as trained); the
    retraining takes ``steps`` of ``batch_size`` states (a share ``state_space_share`` from S, the
    rest imagined; its learning rate annealed with ``lr_schedule=cosine``, or ``constant``), pinned
    to 1 on the enlarged Su with ``pin_unsafe`` (lam_u = 1), with the
    :class:`~sbrl.objectives.BarrierLoss` settings of ``algo.barrier`` updated by ``loss``; eta and
    lam_u are taken over ``samples`` S0 and Su states, c and the maximum over ``episodes`` imagined
    rollouts (together they set the ``unseen`` allowance the sound bounds subtract).

    Beside it, on the trained barrier and the plain Su: the data-only bound
    (:func:`~sbrl.certificates.data_only_bound`) from ``heldout_episodes`` fresh real runs of the
    selected policy (0: not computed), and on 2-D state spaces the grid check
    (:func:`~sbrl.certificates.grid_check`) on ``grid_per_side``^2 points (0: not run). With
    ``grid_barrier_spacing`` > 0 (2-D only) a barrier synthesised by value iteration on a grid of
    that spacing where the policy's runs go (0.05 or that spacing elsewhere, the coarser) replaces
    the network for one more set of bounds
    (:func:`~sbrl.certificates.grid_lower_bound`, on the enlarged Su; refused above
    ``grid_barrier_max_nodes``): the certificate a network cannot reach where the probability of
    entering Su jumps. 0 (the default): not computed.
    """

    model_steps: int = 1000
    model_batch_size: int = 512
    model_lr: float = 3.0e-4
    steps: int = 1000
    episodes: int = 2000
    samples: int = 131072
    batch_size: int = 1024
    state_space_share: float = 0.25
    pin_unsafe: bool = True
    lr_schedule: str = "cosine"
    loss: dict = field(default_factory=lambda: {"lie_weight": 10.0, "adaptive_lie_weight": False})
    heldout_episodes: int = 200
    grid_per_side: int = 201
    grid_barrier_spacing: float = 0.0
    grid_barrier_max_nodes: int = 600_000


@dataclass
class SoftBarrierAlgoConfig:
    """The schema and defaults of ``sbrl-train algo=soft_barrier`` (the YAML holds only what differs)."""

    name: str = "soft_barrier"
    # learned: the neural SDE fitted on the real data (the method); known: the system's own step as the
    # model (sbrl.envs.KnownModelEnv: no model phase, Delta 0), the ablation that isolates the policy phase
    model: str = "learned"
    exploration_std: float = 0.1  # the collector's Gaussian action noise, a fraction of the action half-range
    # the first batches' actions are uniformly random (TorchRL's init_random_frames): the first model's
    # data then spans the action range, not one random policy's narrow band; 0: the policy from the start
    init_random_batches: int = 0
    barrier: BarrierLossConfig = field(default_factory=BarrierLossConfig)
    policy: SoftBarrierPolicyLossConfig = field(default_factory=SoftBarrierPolicyLossConfig)
    expectation: GaussianExpectationConfig = field(default_factory=GaussianExpectationConfig)
    loop: PhaseSizes = field(default_factory=PhaseSizes)
    networks: SoftBarrierNetworks = field(default_factory=SoftBarrierNetworks)
    bound: BoundConfig = field(default_factory=BoundConfig)
    # the guided phase (sbrl.trainers.guide_phase): a plan through the model, tracked and distilled
    # into the policy in imagination at the listed iterations; none by default
    guide: GuideConfig = field(default_factory=GuideConfig)


def register_configs() -> None:
    """Store sbrl's configs in Hydra's ``ConfigStore`` beside TorchRL's, and the ``sbrl_mul`` resolver (idempotent).

    ``${sbrl_mul:a,b}`` is the product of two config values (the baselines' batches: 20 times the
    soft barrier's iterations).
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
    store.store(group="sbrl/schema", name="soft_barrier", node=SoftBarrierAlgoConfig)
