import pytest
import torch

SYSTEM_NAMES = ("sde2d", "cartpole", "rocket", "quadrotor")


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
