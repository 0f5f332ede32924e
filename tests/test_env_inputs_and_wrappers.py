"""Env inputs as users pass them: noise levels and the noise switch, TorchRL's GymEnv over the registered ids, empty batches, integer and bool actions."""

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv
from torchrl.envs.libs.gym import default_info_dict_reader
from torchrl.envs.utils import check_env_specs

from sbrl.envs import GYM_IDS, SDEModelEnv, make, make_system
from sbrl.modules import NeuralSDE

# Every system's noise parameters and a value that differs from its default.
NOISE_OVERRIDES = {
    "sde2d": {"noise": 0.1},
    "cartpole": {"noise": 0.06},
    "rocket": {"position_noise": 0.3, "velocity_noise": 0.02},
    "quadrotor": {"position_noise": 0.2, "velocity_noise": 0.1},
}


# -- 1. noise levels reach the system; the on/off switch is a separate, checked bool ---------------
def _expected_sigma(name, overrides):
    system = make_system(name)
    sigma = system.noise_std.clone()
    if "noise" in overrides:
        sigma[sigma > 0] = overrides["noise"]
    else:
        sigma[0:3], sigma[3:6] = overrides["position_noise"], overrides["velocity_noise"]
    return sigma


def test_noise_overrides_change_noise_std_and_the_measured_step_noise(system_name):
    overrides = NOISE_OVERRIDES[system_name]
    sigma = _expected_sigma(system_name, overrides)
    env = make(system_name, batch_size=20000, seed=0, **overrides)
    torch.testing.assert_close(env.system.noise_std, sigma)
    # Measured: the spread of one step around the noise-free step from the same states.
    td = env.reset()
    action = env.action_spec.low + 0.5 * (env.action_spec.high - env.action_spec.low)
    noisy = env.step(td.set("action", action))["next", "observation"]
    clean = env.system.step(td["observation"], action, noise=False)
    spread = (noisy - clean).std(0)
    expected = sigma * env.system.dt**0.5
    dims = list(env.system.noisy_dims)
    # sde2d's noise enters every substep and feeds through the drift: a hair above sigma sqrt(dt)
    torch.testing.assert_close(spread[dims], expected[dims], rtol=0.04, atol=0.0)
    default = make_system(system_name).step_noise_std[dims]
    assert not torch.allclose(spread[dims], default, rtol=0.1)


def test_a_zero_noise_level_is_a_level_not_the_switch():
    env = make("sde2d", noise=0.0)
    assert env.process_noise is True and env.system.noise_std.tolist() == [0.0, 0.0]


def test_process_noise_switch_turns_the_noise_off(system_name):
    env = make(system_name, batch_size=8, seed=0, process_noise=False)
    td = env.reset()
    action = torch.zeros(8, env.system.action_dim)
    stepped = env.step(td.set("action", action))["next", "observation"]
    torch.testing.assert_close(stepped, env.system.step(td["observation"], action, noise=False), rtol=0, atol=0)


@pytest.mark.parametrize("bad", [0.1, 1, "yes", None])
def test_a_non_bool_switch_is_rejected(bad):
    with pytest.raises(TypeError, match=f"process_noise={bad!r} is invalid: expected True or False"):
        make("sde2d", process_noise=bad)
    with pytest.raises(TypeError, match="process_noise=.* is invalid"):
        gymnasium.make("sbrl/SDE2D-v0", process_noise=bad)
    with pytest.raises(TypeError, match="paper_code_dynamics=.* is invalid"):
        make("cartpole", paper_code_dynamics=bad)


def test_gymnasium_takes_the_noise_level_too():
    env = gymnasium.make("sbrl/Rocket-v0", position_noise=0.3).unwrapped
    assert env.system.noise_std[:3].tolist() == pytest.approx([0.3] * 3)


# -- 2. TorchRL's GymEnv wraps the registered ids ---------------------------------------------------
def test_unknown_keyword_is_a_type_error_naming_what_is_accepted():
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'frameskip'.*it accepts: .*position_noise"):
        make_system("rocket", frameskip=1)
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gymnasium.make("sbrl/Quadrotor-v0", frameskip=1)


def test_torchrl_gym_env_wraps_every_id_and_carries_the_cost(system_name):
    env = GymEnv(GYM_IDS[system_name])
    env.set_info_dict_reader(default_info_dict_reader(["cost", "unsafe_margin"]))
    check_env_specs(env, seed=0)
    horizon = make_system(system_name).horizon
    td = env.rollout(horizon + 5, break_when_any_done=True)
    assert td.shape == (horizon,)
    assert bool(td["next", "truncated"][-1]) and not bool(td["next", "done"][:-1].any())
    cost, margin = td["next", "cost"], td["next", "unsafe_margin"]
    assert cost.shape[0] == horizon and torch.isfinite(margin).all()
    assert torch.equal(cost.bool().reshape(-1), (margin >= 0).reshape(-1))


# -- 3. empty batches and integer actions ------------------------------------------------------------
@pytest.mark.parametrize("batch_size", [0, (4, 0)])
def test_an_empty_batch_is_rejected_up_front(batch_size):
    with pytest.raises(ValueError, match=r"batch_size=.* is invalid: expected None, a positive int.*empty batch"):
        make("sde2d", batch_size=batch_size)
    real = make("sde2d", batch_size=2)
    with pytest.raises(ValueError, match="empty batch"):
        SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=batch_size)


def test_integer_actions_are_cast_in_both_interfaces_and_agree(system_name):
    env = make(system_name, batch_size=1, seed=0, process_noise=False)
    td = env.reset()
    integer = torch.ones(1, env.system.action_dim, dtype=torch.int64)
    out_int = env.step(td.clone().set("action", integer))["next"]
    out_float = env.step(td.clone().set("action", integer.float()))["next"]
    assert out_int["observation"].dtype == torch.float32
    assert torch.equal(out_int["observation"], out_float["observation"])
    assert torch.equal(out_int["reward"], out_float["reward"])

    genv = gymnasium.make(GYM_IDS[system_name], process_noise=False).unwrapped
    genv.reset(options={"state": td["observation"][0].numpy()})
    obs, reward, *_ = genv.step(np.ones(env.system.action_dim, dtype=np.int64))
    np.testing.assert_array_equal(obs, out_float["observation"][0].numpy())
    assert reward == pytest.approx(out_float["reward"].item())


def test_bool_actions_are_rejected_in_both_interfaces():
    env = make("sde2d", batch_size=1, seed=0)
    with pytest.raises(TypeError, match="action has dtype torch.bool"):
        env.step(env.reset().set("action", torch.ones(1, 1, dtype=torch.bool)))
    genv = gymnasium.make("sbrl/SDE2D-v0").unwrapped
    genv.reset(seed=0)
    with pytest.raises(TypeError, match="action has dtype torch.bool"):
        genv.step(np.ones(1, dtype=bool))
    model = SDEModelEnv.from_env(env, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=None)
    with pytest.raises(TypeError, match="action has dtype torch.bool"):
        model.step(TensorDict({"observation": torch.zeros(1, 2), "action": torch.ones(1, 1, dtype=torch.bool)}, [1]))
