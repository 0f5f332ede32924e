"""Build the benchmark systems and their envs by name."""

from __future__ import annotations

import inspect

from sbrl._validation import check_bool

from sbrl.envs.cartpole import Cartpole
from sbrl.envs.quadrotor import Quadrotor
from sbrl.envs.rocket import Rocket
from sbrl.envs.safe_control_env import SafeControlEnv
from sbrl.envs.sde2d import SDE2D
from sbrl.envs.system import ControlSystem

SYSTEMS: dict[str, type[ControlSystem]] = {
    "sde2d": SDE2D,
    "cartpole": Cartpole,
    "rocket": Rocket,
    "quadrotor": Quadrotor,
}


def make_system(name: str, **overrides) -> ControlSystem:
    """The physics of system ``name`` with constructor ``overrides`` (for example ``noise=0.1``).

    An override the system does not take raises ``TypeError`` (Python's convention for an unexpected
    keyword argument, which wrappers such as TorchRL's ``GymEnv`` rely on), listing what it accepts.

    Example:
        >>> make_system("cartpole", paper_code_dynamics=True).paper_code_dynamics
        True
        >>> make_system("pendulum")
        Traceback (most recent call last):
        ...
        ValueError: unknown system 'pendulum'; known systems: sde2d, cartpole, rocket, quadrotor.
        >>> make_system("sde2d", frameskip=1)
        Traceback (most recent call last):
        ...
        TypeError: SDE2D.__init__() got an unexpected keyword argument 'frameskip': unknown override(s) ['frameskip'] for system 'sde2d'; it accepts: drift_coupling, cubic_coefficient, noise, dt, substeps, horizon.
    """
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; known systems: {', '.join(SYSTEMS)}.")
    cls = SYSTEMS[name]
    accepted = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    unknown = sorted(set(overrides) - set(accepted))
    if unknown:
        raise TypeError(
            f"{cls.__name__}.__init__() got an unexpected keyword argument {unknown[0]!r}: unknown "
            f"override(s) {unknown} for system {name!r}; it accepts: {', '.join(accepted)}."
        )
    return cls(**overrides)


def make(
    name: str, batch_size=None, device="cpu", seed: int | None = None, process_noise: bool = True, **overrides
) -> SafeControlEnv:
    """A batched TorchRL env of system ``name`` (one of ``sde2d``, ``cartpole``, ``rocket``, ``quadrotor``).

    Args:
        name (str): the system.
        batch_size (int or sequence, optional): number of parallel copies, each >= 1 (``None``:
            unbatched).
        device: where to simulate. Default ``"cpu"``.
        seed (int, optional): seed of the env's generator.
        process_noise (bool): the switch: process noise on (default) or off.
        **overrides: constructor arguments of the system: coefficients, noise levels (``noise`` for
            ``sde2d`` and ``cartpole``, ``position_noise`` / ``velocity_noise`` for ``rocket`` and
            ``quadrotor``), ``dt``, ``horizon``, ...

    Example:
        >>> env = make("rocket", batch_size=4, seed=1)
        >>> env.reset()["observation"].shape
        torch.Size([4, 13])
        >>> make("sde2d", noise=0.1).system.noise_std
        tensor([0.0000, 0.1000])
    """
    process_noise = check_bool("process_noise", process_noise)
    system = make_system(name, **overrides)
    return SafeControlEnv(system, batch_size=batch_size, device=device, seed=seed, process_noise=process_noise)
