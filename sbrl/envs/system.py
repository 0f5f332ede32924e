"""The physics of a benchmark system, independent of any environment interface.

A :class:`ControlSystem` is a controlled SDE with known structure,

    ds = f(s, a) dt + diag(sigma) dW,

stepped by Euler–Maruyama with the action held over one control interval ``dt`` (zero-order hold),
split into ``substeps``. Noise enters either at every substep (a true SDE, ``noise_per_substep=True``)
or once per control step after the deterministic substeps (``s += sigma * sqrt(dt) * N(0, I)``).
``project`` then maps the state back onto its manifold (unit quaternions).

The TorchRL env (:class:`~sbrl.envs.SafeControlEnv`) and the Gymnasium env
(:class:`~sbrl.envs.gym_env.SafeControlGymEnv`) both call :meth:`ControlSystem.step`, so each
physics exists once. :meth:`ControlSystem.dynamics` is public so that tests and learned components
can use the time derivative without stepping an env.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
from torch import nn

from sbrl._validation import as_real_tensor, check_finite, check_last_dim, check_positive_float, check_positive_int
from sbrl.envs.safety_spec import SafetySpec
from sbrl.stats import gaussian_nll


class ControlSystem(nn.Module):
    """A batched, pure-torch controlled SDE with its safety spec. Subclasses define ``dynamics``.

    Args:
        state_dim (int): size of the state.
        action_low, action_high (sequence of float): the action bounds; actions outside them are
            clipped by :meth:`clip_action` (both env interfaces clip, they never reject).
        dt (float): control interval in seconds.
        substeps (int): Euler substeps per control interval.
        horizon (int): episode length T in control steps.
        noise_std (sequence of float): diffusion coefficient sigma per coordinate (noise std per
            square-root second); zero where no noise enters.
        noise_per_substep (bool): add noise at every substep (``True``) or once per control step.
        safety_spec (SafetySpec): the known sets and reward.
        state_names (sequence of str): a name per coordinate, for plots and docs.
    """

    name: str = "system"
    #: the state coordinates that are angles: the physics is 2 pi-periodic in them (a learned model
    #: can read their sin and cos, :class:`~sbrl.modules.NeuralSDE`'s ``angles``); none by default
    angle_coordinates: tuple[int, ...] = ()

    def __init_subclass__(cls, **kwargs):
        """Every subclass's construction ends by checking its ``dynamics`` once (:meth:`_check_dynamics`)."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return

        @functools.wraps(init)
        def checked_init(self, *args, **kw):
            depth = self.__dict__.get("_init_depth", 0)
            self.__dict__["_init_depth"] = depth + 1
            try:
                init(self, *args, **kw)
            finally:
                self.__dict__["_init_depth"] = depth
            if depth == 0:
                self._check_dynamics()

        cls.__init__ = checked_init

    def __init__(
        self,
        state_dim: int,
        action_low: Sequence[float],
        action_high: Sequence[float],
        dt: float,
        substeps: int,
        horizon: int,
        noise_std: Sequence[float],
        noise_per_substep: bool,
        safety_spec: SafetySpec,
        state_names: Sequence[str],
    ):
        super().__init__()
        self.state_dim = check_positive_int("state_dim", state_dim)
        self.dt = check_positive_float("dt", dt)
        self.substeps = check_positive_int("substeps", substeps)
        self.horizon = check_positive_int("horizon", horizon)
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or not bool((low < high).all()):
            raise ValueError(f"action bounds need low < high, got low={low.tolist()}, high={high.tolist()}.")
        self.action_dim = low.numel()
        sigma = torch.as_tensor(noise_std, dtype=torch.float32).reshape(-1)
        if sigma.numel() != state_dim or not bool((sigma >= 0).all()):
            raise ValueError(f"noise_std must hold {state_dim} non-negative values, got {sigma.tolist()}.")
        if len(state_names) != state_dim:
            raise ValueError(f"state_names must name {state_dim} coordinates, got {list(state_names)}.")
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.register_buffer("noise_std", sigma)
        self.noise_per_substep = bool(noise_per_substep)
        self.safety_spec = safety_spec
        self.state_names = tuple(state_names)

    def _check_dynamics(self) -> None:
        """Call ``dynamics`` on two states of S0 at the middle action: it must return their shape and dtype."""
        name = f"{type(self).__name__}.dynamics"
        states = self.safety_spec.sample_initial(2, torch.Generator(device=self.noise_std.device).manual_seed(0)).to(self.noise_std)
        actions = (0.5 * (self.action_low + self.action_high)).expand(2, self.action_dim)
        try:
            out = self.dynamics(states, actions)
        except Exception as err:
            raise ValueError(f"{name}(state, action) fails on states of shape {tuple(states.shape)} and actions of shape "
                             f"{tuple(actions.shape)}: {type(err).__name__}: {err}") from err
        if not isinstance(out, torch.Tensor) or out.shape != states.shape or out.dtype != states.dtype:
            got = f"shape {tuple(out.shape)} and dtype {out.dtype}" if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(f"{name}(state, action) must return the time derivative with the state's shape and dtype, "
                             f"{tuple(states.shape)} and {states.dtype} here, but returned {got}; stack one derivative per "
                             f"coordinate along the last dimension (torch.stack(..., -1)).")

    # -- physics ---------------------------------------------------------------------------------
    def dynamics(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        """Time derivative ``f(s, a)`` of the deterministic part, shape ``(*batch, state_dim)``."""
        raise NotImplementedError

    def project(self, state: torch.Tensor) -> torch.Tensor:
        """Map a state back onto its manifold after a step (identity unless overridden)."""
        return state

    def kinematics(self, state: torch.Tensor) -> torch.Tensor | None:
        """The part of ``f`` that is kinematics, not physics, shape ``(*batch, state_dim)``; ``None`` if the system has none.

        Kinematics are the relations a state's own definition fixes (the derivative of a position
        is the velocity in the same state, a quaternion turns with the body rates), known without
        knowing a mass, a force or a coefficient; the other coordinates read 0. A learned model
        can take them as its drift's prior (:class:`~sbrl.modules.NeuralSDE`'s ``drift_prior``)
        and learn only the rest. ``None`` here: no coordinate of the base class is kinematic.
        """
        return None

    def model_frame(self, invariant: bool = False, body_fixed_actuators: bool = False):
        """The frame a learned model's drift is best written in, or ``None`` (the state's own coordinates).

        An object with ``out_features`` (int), ``features(state)`` (extra network inputs,
        ``(*batch, out_features)``), ``to_body(state, x)`` and ``to_world(state, x)`` (a drift-shaped
        ``(*batch, state_dim)`` vector into that frame and back), ``kept_coordinates`` (the state
        coordinates the networks still read, ``None`` for all) and ``isotropic_blocks`` (coordinate
        blocks whose diffusion is one value, ``None`` for none), and optionally the drift's structure
        (``linear_features``, ``linear_reads``, ``fixed_coordinates``, ``drift_network``,
        ``constant_diffusion``): :class:`~sbrl.modules.NeuralSDE`'s ``frame``. ``invariant``: the
        networks read only what the dynamics' symmetries leave unchanged; ``body_fixed_actuators``:
        the system's force and torque are affine in the action, so that the drift is linear in known
        inputs. Like :meth:`kinematics` it may use the state's layout and definition only, no mass,
        force or coefficient. ``None`` here.
        """
        return None

    @property
    def step_noise_std(self) -> torch.Tensor:
        """Std of the noise one control step adds to each coordinate: ``sigma * sqrt(dt)``."""
        return self.noise_std * math.sqrt(self.dt)

    @property
    def noisy_dims(self) -> tuple[int, ...]:
        """Coordinates where noise enters."""
        return tuple(int(i) for i in (self.noise_std > 0).nonzero().flatten())

    def transition_nll(self, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """NLL of ``next_state`` under the true one-step density, per noisy coordinate.

        The density is ``N(step(s, a, noise=False), step_noise_std^2)`` on :attr:`noisy_dims`
        (noise-free coordinates have a degenerate density and are left out): exact when the noise
        enters once per control step, and the Gaussian of the summed substep noise otherwise (for
        ``sde2d`` the noise reaching the drift within one step is neglected). Shape
        ``(*batch, len(noisy_dims))``.
        """
        dims = list(self.noisy_dims)
        mean = self.step(state, action, noise=False)[..., dims]
        std = self.step_noise_std[dims]
        return gaussian_nll(next_state[..., dims], mean, std)

    def nll_gap(self, model_nll: torch.Tensor, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """A model's NLL of the transitions less the true density's (:meth:`transition_nll`), per noisy coordinate.

        ``model_nll`` is the model's NLL per state coordinate, ``(*batch, state_dim)`` (a diagonal
        Gaussian's terms, e.g. :meth:`~sbrl.objectives.SDEModelLoss.member_nll` with
        ``coordinates=True``); the result is ``(*batch, len(noisy_dims))``, its columns
        :attr:`noisy_dims`. Over transitions drawn from the system its mean estimates the expected
        KL divergence of the model's one-step density from the truth there: 0 for a perfect model,
        above 0 otherwise.

        Example:
            >>> from sbrl.envs import make_system
            >>> system = make_system("sde2d")
            >>> s, a = torch.zeros(3, 2), torch.zeros(3, 1)
            >>> s2 = system.step(s, a)
            >>> exact = torch.zeros(3, 2)
            >>> exact[:, 1] = system.transition_nll(s, a, s2)[:, 0]   # the true density on s2, the noisy coordinate
            >>> system.nll_gap(exact, s, a, s2)
            tensor([[0.],
                    [0.],
                    [0.]])
        """
        check_last_dim("model_nll", model_nll, self.state_dim)
        return model_nll[..., list(self.noisy_dims)] - self.transition_nll(state, action, next_state)

    def clip_action(self, action: torch.Tensor) -> torch.Tensor:
        """Clip an action to ``[action_low, action_high]``."""
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def check_inputs(self, state: torch.Tensor, action: torch.Tensor) -> None:
        """Raise ``ValueError`` on a wrong shape or a NaN/inf in ``state`` or ``action``."""
        check_last_dim("state", state, self.state_dim)
        check_last_dim("action", action, self.action_dim)
        if state.shape[:-1] != action.shape[:-1]:
            raise ValueError(
                f"state batch shape {tuple(state.shape[:-1])} differs from action batch shape "
                f"{tuple(action.shape[:-1])}; give one action per state."
            )
        check_finite("state", state)
        check_finite("action", action)

    def step(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> torch.Tensor:
        """One control step from ``state`` under ``action`` (clipped to the bounds), batched.

        Args:
            state: ``(*batch, state_dim)``.
            action: ``(*batch, action_dim)``; an integer tensor is cast to the state's dtype, a bool
                or complex one raises ``TypeError``.
            generator: the source of the noise (``None``: torch's global generator).
            noise: ``False`` gives the deterministic (noise-free) step.
        """
        action = as_real_tensor("action", action, state.dtype)
        self.check_inputs(state, action)
        action = self.clip_action(action)
        h = self.dt / self.substeps
        s = state
        noisy = noise and bool(self.noise_std.any())
        for _ in range(self.substeps):
            s = s + h * self.dynamics(s, action)
            if noisy and self.noise_per_substep:
                s = s + self._noise(s, h, generator)
        if noisy and not self.noise_per_substep:
            s = s + self._noise(s, self.dt, generator)
        return self.project(s)

    def task_metrics(self, states: torch.Tensor) -> dict:
        """What says whether the task was done, from real trajectories ``(episodes, T + 1, state_dim)``.

        Each entry is a named group of plain numbers that ``sbrl-train`` writes to ``metrics.json``
        beside s_e and J. None by default; a system whose return alone does not say it (is the
        pole balanced?) overrides this.
        """
        return {}

    def _noise(self, like: torch.Tensor, duration: float, generator) -> torch.Tensor:
        z = torch.randn(like.shape, generator=generator, device=like.device, dtype=like.dtype)
        return z * (self.noise_std * math.sqrt(duration))

    def extra_repr(self) -> str:
        return (
            f"state_dim={self.state_dim}, action_dim={self.action_dim}, dt={self.dt}, "
            f"substeps={self.substeps}, horizon={self.horizon}"
        )
