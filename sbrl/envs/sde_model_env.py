"""The neural-SDE world model as a TorchRL model-based environment."""

from __future__ import annotations

import copy
import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torch import nn
from torchrl.envs.model_based import ModelBasedEnvBase

from sbrl._validation import (
    as_real_tensor, check_bool, check_finite, check_last_dim, check_positive_float, check_positive_int, normalize_batch_size,
)
from sbrl.envs.safe_control_env import SafeControlEnv, safety_entries, safety_output_specs, seed_generator
from sbrl.envs.safety_spec import SafetySpec
from sbrl.envs.system import ControlSystem
from sbrl.modules.neural_sde import SOLVERS, check_sde_interface, euler_maruyama, sdeint_step


MEMBER_SAMPLING = ("trajectory", "step")


class SDEModelEnv(ModelBasedEnvBase):
    """Imagined rollouts of an SDE model (a :class:`~sbrl.modules.NeuralSDE`) with the known reward and sets.

    Contract:

    * ``step`` reads ``observation`` and ``action`` (clipped to the action bounds, as the real env
      does), integrates the SDE over one control interval ``dt`` with ``torchsde.sdeint`` (the
      ``solver`` and ``substeps`` given here) and writes the next ``observation``, ``reward`` =
      r(s_t, a_t) from the safety spec, and ``cost`` / ``unsafe_margin`` of the reached state.
    * it never emits ``done``: a rollout runs its full length for the whole batch.
    * ``reset`` starts from ``observation`` in the input tensordict when present (its batch size sets
      the batch), else samples S0 for ``batch_size`` copies.
    * the noise comes from the env's ``torch.Generator`` (``seed``): one draw of shape
      ``(substeps, *batch, state_dim)`` per step, so a seed reproduces a rollout.
    * nothing is detached: gradients of any function of ``env.rollout`` reach the policy and, unless
      its parameters are frozen, the model. :meth:`imagine` is the same rollout without TorchRL's
      per-step machinery (the fused path the losses use); it gives the same trajectories and
      gradients under the same seed.
    * :meth:`transition` gives the mean and std of one Euler–Maruyama step (the model's Gaussian
      step), which the barrier losses integrate against.
    * with an ensemble (:class:`~sbrl.modules.NeuralSDEEnsemble`) each imagined trajectory of
      :meth:`imagine` is stepped by one member drawn from the env's generator at its start
      (``member_sampling="trajectory"``) or by a fresh draw every step (``"step"``; TorchRL's
      ``step`` path always draws per step); :meth:`transition` is then the members' Gaussians as
      one (their mean and total variance), :meth:`member_transitions` each member's, and with
      ``pessimistic=True`` the barrier losses take the largest E[B(s') | s] over members.

    Args:
        sde (nn.Module): the model: a :class:`~sbrl.modules.NeuralSDE`, or any module with its
            interface (``drift(s, a)``, ``diffusion(s)``, ``state_dim``, ``action_dim``), for
            example known dynamics written by hand.
        safety_spec (SafetySpec): the known S0, Su, S and reward.
        action_low, action_high (tensor-like): the action bounds.
        dt (float): control interval.
        horizon (int): default rollout length of :meth:`imagine`.
        batch_size (int or sequence, optional): copies sampled by a reset without states. TorchRL
            then expects every input tensordict to have this batch size; leave it ``None`` for a
            model env that takes any batch (the batch of the start states given to ``reset``).
        device: where the model runs. Default ``"cpu"``.
        seed (int, optional): seed of the noise and S0 generator.
        substeps (int): solver steps per control interval. Default 1.
        solver (str): ``"euler"`` (Euler–Maruyama, default) or ``"milstein"``.
        process_noise (bool): sample the diffusion (default) or roll out the drift only (the same
            switch as the real env's).

        member_sampling (str): ``"trajectory"`` (default) or ``"step"``: how an ensemble's member is
            drawn in :meth:`imagine` (ignored for a single SDE).
        pessimistic (bool): the barrier's expectation takes the worst member (see above). Default ``False``.
        project (callable, optional): maps each next state back onto the state's manifold (a
            system's :meth:`~sbrl.envs.ControlSystem.project`: the unit quaternion), after every
            step and on :meth:`transition`'s mean; a model whose drift takes the kinematics as its
            prior needs it, since the Euler step of ``q_dot = 1/2 q (x) (0, w)`` lengthens ``q``.
            ``None``: the model's states as integrated. Default ``None``.

    Example:
        >>> from sbrl.envs import make
        >>> from sbrl.modules import NeuralSDE
        >>> real = make("sde2d", batch_size=4, seed=0)
        >>> model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), seed=0)
        >>> td = model.rollout(5, tensordict=model.reset(real.reset()), auto_reset=False)
        >>> td["next", "observation"].shape, bool(td["next", "done"].any())
        (torch.Size([4, 5, 2]), False)
    """

    def __init__(
        self,
        sde: nn.Module,
        safety_spec: SafetySpec,
        action_low,
        action_high,
        dt: float,
        horizon: int,
        batch_size=None,
        device="cpu",
        seed: int | None = None,
        substeps: int = 1,
        solver: str = "euler",
        process_noise: bool = True,
        member_sampling: str = "trajectory",
        pessimistic: bool = False,
        project=None,
    ):
        check_sde_interface(sde)
        if project is not None and not callable(project):
            raise TypeError(f"project must be a callable state -> state (a system's project) or None, got {type(project).__name__}.")
        if not isinstance(safety_spec, SafetySpec):
            raise TypeError(f"safety_spec must be a SafetySpec, got {type(safety_spec).__name__}.")
        if safety_spec.state_dim != sde.state_dim:
            raise ValueError(
                f"the SDE models {sde.state_dim} states but the safety spec has {safety_spec.state_dim}."
            )
        if solver not in SOLVERS:
            raise ValueError(f"solver={solver!r} is not supported; choose one of {SOLVERS}.")
        super().__init__(sde, device=device, batch_size=normalize_batch_size(batch_size))
        # a spec shared with a real env on another device is copied, not moved under that env's feet
        spec_device = next(iter(safety_spec.buffers()), torch.empty(0)).device
        self.safety_spec = safety_spec if spec_device == self.device else copy.deepcopy(safety_spec).to(self.device)
        self.dt = check_positive_float("dt", dt)
        self.horizon = check_positive_int("horizon", horizon)
        self.substeps = check_positive_int("substeps", substeps)
        self.solver = solver
        self.process_noise = check_bool("process_noise", process_noise)
        low = torch.as_tensor(action_low, dtype=torch.float32, device=self.device).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32, device=self.device).reshape(-1)
        if low.numel() != sde.action_dim or high.numel() != sde.action_dim:
            raise ValueError(f"action bounds must have {sde.action_dim} entries, got {low.tolist()} and {high.tolist()}.")
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        if member_sampling not in MEMBER_SAMPLING:
            raise ValueError(f"member_sampling={member_sampling!r} is unknown; choose one of {MEMBER_SAMPLING}.")
        self.member_sampling = member_sampling
        self.pessimistic = check_bool("pessimistic", pessimistic)
        self.project = project
        self.rng = torch.Generator(device=self.device)
        seed_generator(self.rng, seed)
        self._make_specs()

    @classmethod
    def from_env(cls, env: SafeControlEnv, sde: nn.Module, **kwargs) -> "SDEModelEnv":
        """A model env with the safety spec, action bounds, ``dt`` and horizon of a real env."""
        if not isinstance(env, SafeControlEnv):
            raise TypeError(f"env must be a SafeControlEnv (see sbrl.envs.make), got {type(env).__name__}.")
        system = env.system
        kwargs.setdefault("device", env.device)
        kwargs.setdefault("batch_size", env.batch_size)
        return cls(sde, system.safety_spec, system.action_low, system.action_high, system.dt, system.horizon, **kwargs)

    @property
    def sde(self) -> nn.Module:
        """The SDE model (also ``world_model``)."""
        return self.world_model

    def with_safety_spec(self, safety_spec: SafetySpec, seed: int | None = None) -> "SDEModelEnv":
        """A model env over the same SDE (shared, not copied) with another safety spec, e.g. a dilated Su.

        ``seed=None`` seeds the new env from a draw of this env's generator (reproducible, not a copy
        of this env's noise).
        """
        if seed is None:
            seed = int(torch.randint(2**62, (1,), generator=self.rng, device=self.device))
        return self._like(safety_spec, seed)

    def _like(self, safety_spec: SafetySpec, seed: int) -> "SDEModelEnv":
        return SDEModelEnv(
            self.sde, safety_spec, self.action_low, self.action_high, self.dt, self.horizon,
            batch_size=self.batch_size, device=self.device, seed=seed,
            substeps=self.substeps, solver=self.solver, process_noise=self.process_noise,
            member_sampling=self.member_sampling, pessimistic=self.pessimistic, project=self.project,
        )

    def transition(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``s + f(s, a) dt`` and std ``g(s) sqrt(dt)`` of one Euler–Maruyama step over ``dt``.

        The action is clipped to the bounds, as in :meth:`step`. This is the exact step density with
        one Euler substep (and the one-step Gaussian approximation with more); with the noise
        switched off the std is zero.
        """
        check_last_dim("state", state, self.sde.state_dim)
        if self.members > 1 and self.sde.assignment is None:
            # the members' Gaussians as one: their mean, and the total variance (within plus between members)
            means, stds = self.member_transitions(state, action)
            return means.mean(0), ((stds**2).mean(0) + means.var(0, unbiased=False)).sqrt()
        action = self._clip(action)
        mean = self._projected(state + self.sde.drift(state, action) * self.dt)
        if not self.process_noise:
            return mean, torch.zeros_like(mean)
        return mean, self.sde.diffusion(state) * math.sqrt(self.dt)

    @property
    def members(self) -> int:
        """The model's ensemble size (1 for a single SDE)."""
        return int(getattr(self.sde, "members", 1))

    def member_transitions(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's step Gaussian, means and stds ``(members, *batch, d)`` (one member: a leading 1)."""
        action = self._clip(action)
        if self.members == 1:
            mean, std = self.transition(state, action)
            return mean.unsqueeze(0), std.unsqueeze(0)
        mean, std = self.sde.member_transition(state, action, self.dt)
        return self._projected(mean), (std if self.process_noise else torch.zeros_like(std))

    def member_spread(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The members' disagreement at ``(s, a)``: the norm of the members' std of their step means, ``(*batch,)``, in state units.

        It is ``std_e(mean_e).norm(dim=-1)``, written as a norm of the deviations so that its
        gradient stays finite where the members agree (0 for a single SDE). The loop logs its mean
        where the policy goes (``model/disagreement``); the policy loss can penalise it
        (:class:`~sbrl.objectives.SoftBarrierPolicyLoss`'s ``disagreement_weight``).
        """
        means, _ = self.member_transitions(state, action)
        deviations = means - means.mean(0, keepdim=True)
        return torch.linalg.vector_norm(deviations, dim=(0, -1)) / math.sqrt(means.shape[0])

    def draw_members(self, batch) -> torch.Tensor:
        """A member index per state of ``batch`` (shape), from this env's generator."""
        return torch.randint(self.members, tuple(batch), generator=self.rng, device=self.device)

    def _make_specs(self) -> None:
        bs, dev = self.batch_size, self.device
        self.observation_spec = Composite(**safety_output_specs(self.sde.state_dim, bs, dev), shape=bs, device=dev)
        self.action_spec = Bounded(
            low=self.action_low.expand(*bs, -1), high=self.action_high.expand(*bs, -1),
            shape=(*bs, self.sde.action_dim), device=dev, dtype=torch.float32,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), device=dev, dtype=torch.float32)
        flag = Categorical(2, shape=(*bs, 1), device=dev, dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), shape=bs, device=dev)

    # -- the transition, shared by step and imagine --------------------------------------------
    def _draw_noise(self, state: torch.Tensor) -> torch.Tensor:
        """Standard normals for one step, ``(substeps, *batch, state_dim)``; zeros with noise off."""
        shape = (self.substeps, *state.shape)
        if not self.process_noise:
            return torch.zeros(shape, device=state.device, dtype=state.dtype)
        return torch.randn(shape, generator=self.rng, device=state.device, dtype=state.dtype)

    def _clip(self, action: torch.Tensor) -> torch.Tensor:
        action = as_real_tensor("action", action)
        check_last_dim("action", action, self.sde.action_dim)
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def _outputs(self, state, action, next_state) -> dict:
        return {
            "observation": next_state,
            "reward": self.safety_spec.reward(state, action).unsqueeze(-1),
            **safety_entries(self.safety_spec, next_state),
        }

    def next_state(self, state: torch.Tensor, action: torch.Tensor, fused: bool = False) -> torch.Tensor:
        """One control step of the model from ``state`` under the clipped ``action``, with this env's noise.

        ``torchsde.sdeint`` over ``dt``; ``fused=True`` (what :meth:`imagine` uses) takes the written
        out Euler–Maruyama step instead when the solver is Euler (the same numbers, less overhead).
        """
        if self.members > 1 and self.sde.assignment is None:  # a step outside imagine: a member per state and step
            with self.sde.assigned(self.draw_members(state.shape[:-1])):
                return self.next_state(state, action, fused)
        z = self._draw_noise(state)
        if fused and self.solver == "euler":
            return self._projected(euler_maruyama(self.sde, state, action, self.dt, z))
        return self._projected(sdeint_step(self.sde, state, action, self.dt, z, solver=self.solver))

    def _projected(self, state: torch.Tensor) -> torch.Tensor:
        return state if self.project is None else self.project(state)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("observation")
        check_last_dim("observation", state, self.sde.state_dim)
        action = self._clip(tensordict.get("action"))
        next_state = self.next_state(state, action)
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {**self._outputs(state, action, next_state), "done": done, "terminated": done.clone()},
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "observation" in tensordict.keys():
            state = tensordict.get("observation")
            check_last_dim("observation", state, self.sde.state_dim)
            check_finite("observation", state)
            shape = tensordict.batch_size
        else:
            shape = tensordict.batch_size if tensordict is not None and tensordict.batch_dims else self.batch_size
            state = self.safety_spec.sample_initial(shape.numel(), self.rng).reshape(*shape, self.sde.state_dim)
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {"observation": state, **safety_entries(self.safety_spec, state), "done": done, "terminated": done.clone()},
            batch_size=shape,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        seed_generator(self.rng, seed)

    # -- the fused closed-loop rollout ---------------------------------------------------------
    def imagine(self, policy, initial_state: torch.Tensor, horizon: int | None = None) -> TensorDict:
        """Closed-loop rollout of ``policy`` from ``initial_state``, with gradients, without TorchRL's per-step overhead.

        Gives the same tensordict entries as ``env.rollout(horizon, policy, tensordict=env.reset(td),
        auto_reset=False)`` (``observation``, ``action`` and ``next``'s ``observation``, ``reward``,
        ``cost``, ``unsafe_margin``), of shape ``(*batch, horizon)``, from the same noise draws. With
        the Euler solver it integrates with :func:`~sbrl.modules.euler_maruyama`; other solvers go through
        ``torchsde``.

        Args:
            policy: a module reading ``observation`` from a tensordict and writing ``action``.
            initial_state: ``(*batch, state_dim)`` start states.
            horizon: number of steps (default: the env's horizon).
        """
        horizon = self.horizon if horizon is None else check_positive_int("horizon", horizon)
        check_last_dim("initial_state", initial_state, self.sde.state_dim)
        check_finite("initial_state", initial_state)
        batch = initial_state.shape[:-1]
        state = initial_state
        states, actions = [], []
        members = self.draw_members(batch) if self.members > 1 else None
        for _ in range(horizon):
            action = self._clip(policy(TensorDict({"observation": state}, batch_size=batch)).get("action"))
            if members is None:
                next_state = self.next_state(state, action, fused=True)
            else:
                if self.member_sampling == "step" and states:
                    members = self.draw_members(batch)
                with self.sde.assigned(members):
                    next_state = self.next_state(state, action, fused=True)
            states.append(state)
            actions.append(action)
            state = next_state
        t_dim = len(batch)
        observation, action = torch.stack(states, t_dim), torch.stack(actions, t_dim)
        next_observation = torch.cat((observation.narrow(t_dim, 1, horizon - 1), state.unsqueeze(t_dim)), t_dim)
        # reward, cost and margin once over the whole trajectory (same values as per step, fewer calls)
        out = TensorDict(
            {"observation": observation, "action": action, "next": self._outputs(observation, action, next_observation)},
            batch_size=(*batch, horizon),
            device=self.device,
        )
        return out


class SystemDynamics(nn.Module):
    """A :class:`~sbrl.envs.ControlSystem` behind the SDE interface: ``drift`` its dynamics, ``diffusion`` its noise levels."""

    def __init__(self, system: ControlSystem):
        super().__init__()
        self.system = system
        self.state_dim, self.action_dim = system.state_dim, system.action_dim

    def drift(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.system.dynamics(state, self.system.clip_action(action))

    def diffusion(self, state: torch.Tensor) -> torch.Tensor:
        return self.system.noise_std.expand_as(state)


class KnownModelEnv(SDEModelEnv):
    """The model env whose transition is the real system's own step: the known-model mode of the method.

    Everything of :class:`SDEModelEnv` (specs, reset, rollouts, :meth:`imagine`, the losses that read
    it) with the system's exact step in place of a learned SDE: its integrator and substeps, its
    noise (per substep or once per step, from this env's generator) and its post-step projection
    (the quaternion renormalisation of the rigid bodies). :meth:`transition` is the noise-free step
    with the system's per-step noise std (exact where the noise enters once per control step; the
    one-step Gaussian approximation where it enters per substep, as on ``sde2d``). It is what a user
    with a known model runs (certificate synthesis), and the ablation that separates the policy
    optimiser from the world model: with it, Delta is 0.

    Args:
        system (ControlSystem): the physics.
        safety_spec (SafetySpec, optional): the sets and reward; default the system's own.
        batch_size, device, seed, process_noise: as :class:`SDEModelEnv`.

    Example:
        >>> from sbrl.envs import make
        >>> from sbrl.control import reference_controller
        >>> real = make("rocket")
        >>> known = KnownModelEnv.from_env(real, seed=0)
        >>> td = known.imagine(reference_controller(real), real.safety_spec.sample_initial(3))
        >>> td["next", "observation"].shape, bool(torch.allclose(td["next", "observation"][..., 6:10].norm(dim=-1), torch.ones(3, 40)))
        (torch.Size([3, 40, 13]), True)
    """

    def __init__(self, system: ControlSystem, safety_spec: SafetySpec | None = None, batch_size=None, device="cpu",
                 seed: int | None = None, process_noise: bool = True):
        if not isinstance(system, ControlSystem):
            raise TypeError(f"system must be a ControlSystem, got {type(system).__name__}.")
        super().__init__(
            SystemDynamics(system), system.safety_spec if safety_spec is None else safety_spec, system.action_low,
            system.action_high, system.dt, system.horizon, batch_size=batch_size, device=device, seed=seed,
            substeps=system.substeps, process_noise=process_noise,
        )

    @classmethod
    def from_env(cls, env: SafeControlEnv, **kwargs) -> "KnownModelEnv":
        """The known model of a real env's system (its device and batch size unless given)."""
        if not isinstance(env, SafeControlEnv):
            raise TypeError(f"env must be a SafeControlEnv (see sbrl.envs.make), got {type(env).__name__}.")
        kwargs.setdefault("device", env.device)
        kwargs.setdefault("batch_size", env.batch_size)
        return cls(env.system, **kwargs)

    @property
    def system(self) -> ControlSystem:
        return self.sde.system

    def _like(self, safety_spec: SafetySpec, seed: int) -> "KnownModelEnv":
        return KnownModelEnv(self.system, safety_spec, batch_size=self.batch_size, device=self.device, seed=seed,
                             process_noise=self.process_noise)

    def next_state(self, state: torch.Tensor, action: torch.Tensor, fused: bool = False) -> torch.Tensor:
        """The system's own step (integrator, substeps, noise, projection), noise from this env's generator."""
        return self.system.step(state, action, generator=self.rng, noise=self.process_noise)

    def transition(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The noise-free step and the system's per-step noise std (zero with the noise off)."""
        check_last_dim("state", state, self.system.state_dim)
        mean = self.system.step(state, self._clip(action), noise=False)
        if not self.process_noise:
            return mean, torch.zeros_like(mean)
        return mean, self.system.step_noise_std.expand_as(mean)
