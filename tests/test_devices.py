"""The device option: the same code on an accelerator (run where one exists; skipped on CPU-only machines)."""

import pytest
import torch
from tensordict import TensorDict

from sbrl.envs import SDEModelEnv, make
from sbrl.modules import NeuralSDE

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_cpu_device_is_explicit_everywhere(system_name):
    env = make(system_name, batch_size=4, seed=0, device="cpu")
    td = env.rollout(3, break_when_any_done=False)
    assert td.device == torch.device("cpu") and td["next", "observation"].device.type == "cpu"


@cuda
def test_envs_and_model_env_run_on_cuda(system_name):
    real = make(system_name, batch_size=64, seed=0, device="cuda")
    td = real.rollout(5, break_when_any_done=False)
    assert td["next", "observation"].is_cuda
    sde = NeuralSDE(real.system.state_dim, real.system.action_dim, hidden=16, depth=1)
    model = SDEModelEnv.from_env(real, sde, seed=0)
    out = model.rollout(5, tensordict=model.reset(TensorDict(observation=td["observation"][:, 0], batch_size=[64])), auto_reset=False)
    assert out["next", "observation"].is_cuda


@cuda
def test_model_env_on_cuda_leaves_a_cpu_real_env_alone():
    real = make("sde2d", batch_size=8, seed=0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), device="cuda")
    assert model.safety_spec.initial_set.center.is_cuda
    assert not real.safety_spec.initial_set.center.is_cuda
    real.rollout(3, break_when_any_done=False)
