"""Gymnasium registrations of the benchmark systems: single copy, NumPy in and out.

The physics is the same :class:`~sbrl.envs.system.ControlSystem` the TorchRL env steps (one
implementation of each system). ``info["cost"]`` is 1.0 when the reached state lies in Su and
``info["unsafe_margin"]`` its signed margin (both NumPy float32 scalars). Out-of-bound actions are clipped and integer actions
cast to float32, as in the TorchRL env; bool or complex actions raise ``TypeError`` in both.
``reset(options={"state": s})`` starts from a given state.

TorchRL's own wrapper takes these ids too: ``torchrl.envs.GymEnv("sbrl/Rocket-v0")`` (an unknown
keyword argument is a ``TypeError``, so the wrapper's ``frameskip`` probe falls back as it expects).
Its ``info`` entries reach the TorchRL side through an info-dict reader::

    from torchrl.envs.libs.gym import default_info_dict_reader
    env = GymEnv("sbrl/Rocket-v0").set_info_dict_reader(default_info_dict_reader(["cost", "unsafe_margin"]))
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from sbrl._validation import as_real_tensor, check_bool, check_finite

GYM_IDS = {
    "sde2d": "sbrl/SDE2D-v0",
    "cartpole": "sbrl/Cartpole-v0",
    "rocket": "sbrl/Rocket-v0",
    "quadrotor": "sbrl/Quadrotor-v0",
}


class SafeControlGymEnv(gym.Env):
    """One copy of a benchmark system as a ``gymnasium.Env``.

    Args:
        system (str): the system name (see ``sbrl.envs.SYSTEMS``).
        process_noise (bool): the switch: process noise on (default) or off.
        **overrides: constructor arguments of the system (noise levels among them, e.g. ``noise=0.1``).

    Example:
        >>> import gymnasium, sbrl
        >>> env = gymnasium.make("sbrl/SDE2D-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        >>> obs.shape, float(info["cost"])
        ((2,), 0.0)
    """

    metadata = {"render_modes": []}

    def __init__(self, system: str = "sde2d", process_noise: bool = True, **overrides):
        from sbrl.envs.registry import make_system

        self.system = make_system(system, **overrides)
        self.process_noise = check_bool("process_noise", process_noise)
        sys = self.system
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(sys.state_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(
            sys.action_low.numpy(), sys.action_high.numpy(), shape=(sys.action_dim,), dtype=np.float32
        )
        self._rng = torch.Generator()
        self._rng.manual_seed(int(np.random.SeedSequence().generate_state(1)[0]))
        self._state: torch.Tensor | None = None
        self._t = 0

    def _as_tensor(self, name: str, value, size: int) -> torch.Tensor:
        array = np.asarray(value)
        if array.shape != (size,):
            raise ValueError(f"{name} has shape {array.shape}, expected ({size},).")
        tensor = as_real_tensor(name, torch.as_tensor(array.copy())).unsqueeze(0)
        check_finite(name, tensor)
        return tensor

    def _info(self) -> dict:
        # NumPy float32 scalars (not Python floats): TorchRL's info-dict readers read their dtype.
        margin = np.float32(self.system.safety_spec.unsafe_margin(self._state)[0])
        return {"cost": np.float32(margin >= 0), "unsafe_margin": margin}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng.manual_seed(int(seed))
        if options and "state" in options:
            self._state = self._as_tensor("options['state']", options["state"], self.system.state_dim)
        else:
            self._state = self.system.safety_spec.sample_initial(1, self._rng)
        self._t = 0
        return self._state[0].numpy().copy(), self._info()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step().")
        action = self._as_tensor("action", action, self.system.action_dim)
        reward = float(self.system.safety_spec.reward(self._state, self.system.clip_action(action))[0])
        self._state = self.system.step(self._state, action, generator=self._rng, noise=self.process_noise)
        self._t += 1
        truncated = self._t >= self.system.horizon
        return self._state[0].numpy().copy(), reward, False, truncated, self._info()


def register_envs() -> None:
    """Register every system with Gymnasium (idempotent); ``import sbrl`` calls it."""
    for name, env_id in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="sbrl.envs.gym_env:SafeControlGymEnv", kwargs={"system": name})
