import os

import pytest
import torch

# under pytest-xdist (pyproject's addopts run the suite on every core) each worker keeps one torch
# thread: two workers of two threads each on two cores slow a torch op up to 50x
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)

SYSTEM_NAMES = ("sde2d", "cartpole", "rocket", "quadrotor")

# sbrl-train overrides of a run of a few seconds: a handful of steps per phase and in the final measurement
SHORT_RUN = [
    "algo.loop.model_steps=10", "algo.loop.barrier_steps=10", "algo.loop.barrier_batch_size=64", "algo.loop.policy_steps=2",
    "algo.loop.policy_batch_size=8", "algo.loop.imagined_episodes=4", "algo.bound.steps=10", "algo.bound.episodes=10",
    "algo.bound.batch_size=64", "algo.bound.model_steps=10", "algo.bound.heldout_episodes=20", "algo.bound.grid_per_side=21",
    "evaluation.episodes=20", "final.episodes=20", "progress=false",
]


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    yield


@pytest.fixture(params=SYSTEM_NAMES)
def system_name(request):
    return request.param


def fixed_policy(env, scale=0.3):
    """A deterministic, state-dependent policy inside the action bounds (no RNG involved)."""
    from tensordict.nn import TensorDictModule

    system = env.system
    low, high = system.action_low, system.action_high

    def act(observation):
        mix = torch.tanh(scale * observation.sum(-1, keepdim=True)).expand(*observation.shape[:-1], system.action_dim)
        return low + (high - low) * (0.5 + 0.25 * mix)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])
