"""A batched TorchRL environment over a :class:`~sbrl.envs.system.ControlSystem`."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sbrl._validation import as_real_tensor, check_bool, check_finite, check_last_dim, normalize_batch_size
from sbrl.envs.system import ControlSystem


def safety_output_specs(state_dim: int, batch_size: torch.Size, device) -> dict:
    """The observation entries every sbrl env writes: ``observation``, ``cost``, ``unsafe_margin``."""
    return dict(
        observation=Unbounded(shape=(*batch_size, state_dim), device=device, dtype=torch.float32),
        cost=Unbounded(shape=(*batch_size, 1), device=device, dtype=torch.float32),
        unsafe_margin=Unbounded(shape=(*batch_size, 1), device=device, dtype=torch.float32),
    )


def seed_generator(rng: torch.Generator, seed: int | None) -> None:
    """Seed ``rng`` with ``seed``, or with a draw from torch's global generator when ``None``
    (so that ``torch.manual_seed`` still makes a run reproducible)."""
    rng.manual_seed(int(torch.empty((), dtype=torch.int64).random_()) if seed is None else int(seed))


def safety_entries(spec, state: torch.Tensor) -> dict:
    """``cost`` (1.0 inside Su) and ``unsafe_margin`` of ``state``, each of shape ``(*batch, 1)``."""
    margin = spec.unsafe_margin(state).unsqueeze(-1)
    return {"cost": (margin >= 0).to(state.dtype), "unsafe_margin": margin}


class SafeControlEnv(EnvBase):
    """``batch_size`` independent copies of a benchmark system in one tensor, as a TorchRL env.

    Contract:

    * keys: ``observation`` (the full state, float32), ``action`` (``Bounded`` spec; out-of-bound
      actions are **clipped** to the bounds, never rejected; integer actions are cast to float32,
      bool or complex ones raise ``TypeError``), ``reward`` = r(s_t, a_t) (the known
      reward of the state the step starts from), ``cost`` (1.0 when the state the step reaches lies
      in Su), ``unsafe_margin`` (signed margin of that state, positive inside Su), ``step_count`` and
      ``done``/``terminated``/``truncated``. Entering Su does not end an episode; every copy is
      truncated at the horizon T.
    * reset samples S0; with ``env.reset(td, set_state=True)`` it starts from ``td["observation"]``
      instead. A ``"_reset"`` mask resets only the masked copies (TorchRL merges the rest).
    * a NaN/inf or wrongly shaped action or state raises ``ValueError``.
    * the noise comes from the env's own ``torch.Generator`` (``seed`` / ``set_seed``), so a seed
      reproduces a rollout bitwise.

    Args:
        system (ControlSystem): the physics and safety spec.
        batch_size (int or sequence of int, optional): number of copies (each >= 1; an empty batch
            is rejected); ``None`` for one unbatched copy.
        device (str or torch.device): where the state lives. Default ``"cpu"``.
        seed (int, optional): seed of the noise and S0 generator. ``None`` draws one from torch's
            global generator (so ``torch.manual_seed`` still makes a run reproducible).
        process_noise (bool): ``False`` switches the process noise off (a switch, not a level: the
            noise level is the system's own parameter, e.g. ``make("sde2d", noise=0.1)``). Default
            ``True``.

    Example:
        >>> from sbrl.envs import make
        >>> env = make("sde2d", batch_size=8, seed=0)
        >>> td = env.rollout(env.horizon)
        >>> td.shape, td["next", "cost"].shape
        (torch.Size([8, 100]), torch.Size([8, 100, 1]))
        >>> bool(td["next", "truncated"][:, -1].all())
        True
    """

    _supports_set_state = True

    def __init__(
        self,
        system: ControlSystem,
        batch_size=None,
        device="cpu",
        seed: int | None = None,
        process_noise: bool = True,
    ):
        if not isinstance(system, ControlSystem):
            raise TypeError(f"system must be a ControlSystem, got {type(system).__name__}.")
        batch_size = normalize_batch_size(batch_size)
        super().__init__(device=device, batch_size=batch_size)
        self.system = system.to(self.device)
        self.process_noise = check_bool("process_noise", process_noise)
        self.rng = torch.Generator(device=self.device)
        seed_generator(self.rng, seed)
        self._make_specs()

    # -- specs -----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        bs, dev, sys = self.batch_size, self.device, self.system
        outputs = safety_output_specs(sys.state_dim, bs, dev)
        step_count = Unbounded(shape=(*bs, 1), device=dev, dtype=torch.int64)
        self.observation_spec = Composite(**outputs, step_count=step_count, shape=bs, device=dev)
        self.state_spec = Composite(
            observation=outputs["observation"].clone(), step_count=step_count.clone(), shape=bs, device=dev
        )
        self.action_spec = Bounded(
            low=sys.action_low.expand(*bs, sys.action_dim),
            high=sys.action_high.expand(*bs, sys.action_dim),
            shape=(*bs, sys.action_dim),
            device=dev,
            dtype=torch.float32,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), device=dev, dtype=torch.float32)
        flag = Categorical(2, shape=(*bs, 1), device=dev, dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=bs, device=dev
        )

    @property
    def safety_spec(self):
        """The :class:`~sbrl.envs.SafetySpec` of the system (S0, Su, S, reward)."""
        return self.system.safety_spec

    @property
    def horizon(self) -> int:
        """Episode length T in control steps."""
        return self.system.horizon

    # -- dynamics --------------------------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("observation")
        action = as_real_tensor("action", tensordict.get("action"), state.dtype)
        next_state = self.system.step(state, action, generator=self.rng, noise=self.process_noise)
        step_count = tensordict.get("step_count") + 1
        truncated = step_count >= self.horizon
        return TensorDict(
            {
                "observation": next_state,
                "reward": self.safety_spec.reward(state, self.system.clip_action(action)).unsqueeze(-1),
                **safety_entries(self.safety_spec, next_state),
                "step_count": step_count,
                "done": truncated.clone(),
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated,
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = tensordict.batch_size if tensordict is not None else self.batch_size
        if kwargs.get("set_state") and tensordict is not None and "observation" in tensordict.keys():
            given = tensordict.get("observation")
            check_last_dim("observation", given, self.system.state_dim)
            check_finite("observation", given)
            state = given.to(self.device, torch.float32).expand(*shape, self.system.state_dim).clone()
        else:
            state = self.safety_spec.sample_initial(shape.numel(), self.rng).reshape(*shape, self.system.state_dim)
        step_count = torch.zeros(*shape, 1, dtype=torch.int64, device=self.device)
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": state,
                **safety_entries(self.safety_spec, state),
                "step_count": step_count,
                "done": done,
                "terminated": done.clone(),
                "truncated": done.clone(),
            },
            batch_size=shape,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        seed_generator(self.rng, seed)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict``, except that an empty state leaves the env as built.

        The env's only tensors are the system's constants (action bounds, noise levels), set by its
        constructor. TorchRL's ``Collector`` saves an empty env state for a plain (untransformed)
        env and loads it back strictly, so without this a stock ``Trainer`` over a ``SafeControlEnv``
        could save its ``state_dict`` but never load it.
        """
        return super().load_state_dict(state_dict, strict=strict and len(state_dict) > 0, assign=assign)
