"""The batched TorchRL envs, the safety specs and the Gymnasium registrations."""

import gymnasium
import numpy as np
import pytest
import torch
from conftest import SYSTEM_NAMES, fixed_policy
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import sbrl
from sbrl.envs import GYM_IDS, make, make_system


@pytest.mark.parametrize("batch_size", [None, 5, (2, 3)])
def test_check_env_specs(system_name, batch_size):
    check_env_specs(make(system_name, batch_size=batch_size, seed=0))


def test_gymnasium_check_env(system_name):
    env = gymnasium.make(GYM_IDS[system_name])
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and "cost" in info


def test_reset_samples_initial_set_and_rollout_runs_full_horizon(system_name):
    env = make(system_name, batch_size=64, seed=0)
    td = env.rollout(env.horizon + 5, fixed_policy(env), break_when_any_done=False)
    spec = env.safety_spec
    assert spec.in_initial(td["observation"][:, 0]).all()
    assert td["next", "truncated"][:, env.horizon - 1].all()
    assert not td["next", "done"][:, : env.horizon - 1].any()
    assert not td["next", "terminated"].any()


def test_unsafe_samples_are_unsafe_and_margin_sign_matches_indicator(system_name):
    spec = make_system(system_name).safety_spec
    g = torch.Generator().manual_seed(0)
    su = spec.sample_unsafe(5000, g)
    assert spec.is_unsafe(su).all()
    states = torch.cat([spec.sample_state_space(5000, g), su, spec.sample_initial(500, g)])
    margin = spec.unsafe_margin(states)
    assert ((margin >= 0) == spec.is_unsafe(states)).all()
    assert (margin < 0).any() and (margin >= 0).any()


def test_margin_is_one_lipschitz(system_name):
    spec = make_system(system_name).safety_spec
    g = torch.Generator().manual_seed(1)
    x = torch.cat([spec.sample_state_space(4000, g), spec.sample_unsafe(4000, g)])
    y = x + 0.3 * torch.randn(x.shape, generator=g)
    gap = (spec.unsafe_margin(x) - spec.unsafe_margin(y)).abs()
    assert (gap <= (x - y).norm(dim=-1) + 1e-5).all()


def test_cost_equals_indicator_of_next_state(system_name):
    env = make(system_name, batch_size=256, seed=0)
    td = env.rollout(env.horizon, fixed_policy(env, scale=1.0), break_when_any_done=False)
    unsafe = env.safety_spec.is_unsafe(td["next", "observation"]).float().unsqueeze(-1)
    assert torch.equal(td["next", "cost"], unsafe)
    margin = env.safety_spec.unsafe_margin(td["next", "observation"]).unsqueeze(-1)
    assert torch.equal(td["next", "unsafe_margin"], margin)


def test_cartpole_zero_force_reaches_unsafe_set():
    """A non-trivial cost signal: the falling pole drags the cart into x <= -0.75."""
    env = make("cartpole", batch_size=64, seed=0)
    td = env.rollout(env.horizon, lambda td: td.set("action", torch.zeros(64, 1)), break_when_any_done=False)
    assert td["next", "cost"].sum() > 0


def test_reward_is_known_reward_of_current_state(system_name):
    env = make(system_name, batch_size=32, seed=0)
    td = env.rollout(10, fixed_policy(env), break_when_any_done=False)
    expected = env.safety_spec.reward(td["observation"], td["action"]).unsqueeze(-1)
    torch.testing.assert_close(td["next", "reward"], expected)


def test_same_seed_bitwise_equal_rollouts_with_noise(system_name):
    runs = []
    for seed in (7, 7, 8):
        env = make(system_name, batch_size=32, seed=seed)
        runs.append(env.rollout(env.horizon, fixed_policy(env), break_when_any_done=False)["next", "observation"])
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0], runs[2])


def test_set_seed_reproduces(system_name):
    env = make(system_name, batch_size=8, seed=0)
    env.set_seed(11)
    a = env.rollout(20, fixed_policy(env), break_when_any_done=False)["next", "observation"]
    env.set_seed(11)
    b = env.rollout(20, fixed_policy(env), break_when_any_done=False)["next", "observation"]
    assert torch.equal(a, b)


def test_reset_to_given_states_and_partial_reset():
    env = make("sde2d", batch_size=4, seed=0)
    start = torch.tensor([[0.5, 0.5], [1.0, -1.0], [0.0, 0.0], [-2.0, 0.0]])
    td = env.reset(TensorDict({"observation": start}, batch_size=[4]), set_state=True)
    assert torch.equal(td["observation"], start)
    td = env.rand_step(td)["next"]
    mask = torch.tensor([[True], [False], [False], [True]])
    td.set("_reset", mask)
    out = env.reset(td, set_state=False)
    kept = out["observation"][1:3]
    assert torch.equal(kept, td["observation"][1:3])
    assert env.safety_spec.in_initial(out["observation"][[0, 3]]).all()
    assert out["step_count"][1:3].eq(1).all() and out["step_count"][[0, 3]].eq(0).all()


def test_out_of_bound_actions_are_clipped_in_both_interfaces(system_name):
    env = make(system_name, batch_size=1, seed=0, process_noise=False)
    system = env.system
    td = env.reset()
    huge = torch.full((1, system.action_dim), 1e3)
    stepped = env.step(td.clone().set("action", huge))["next", "observation"]
    at_bound = env.step(td.clone().set("action", system.action_high.unsqueeze(0)))["next", "observation"]
    assert torch.equal(stepped, at_bound)

    genv = sbrl.envs.SafeControlGymEnv(system_name, process_noise=False)
    genv.reset(seed=0, options={"state": td["observation"][0].numpy()})
    obs, *_ = genv.step(np.full(system.action_dim, 1e3, dtype=np.float32))
    np.testing.assert_array_equal(obs, at_bound[0].numpy())


def test_gym_and_torchrl_share_the_dynamics(system_name):
    env = make(system_name, batch_size=1, seed=0, process_noise=False)
    genv = gymnasium.make(GYM_IDS[system_name], process_noise=False).unwrapped
    obs, _ = genv.reset(seed=0)
    td = env.reset(TensorDict({"observation": torch.from_numpy(obs).unsqueeze(0)}, batch_size=[1]), set_state=True)
    policy = fixed_policy(env)
    for _ in range(5):
        td = policy(td)
        obs, reward, terminated, truncated, info = genv.step(td["action"][0].numpy())
        td = env.step(td)
        np.testing.assert_array_equal(obs, td["next", "observation"][0].numpy())
        assert reward == pytest.approx(td["next", "reward"].item())
        assert info["cost"] == td["next", "cost"].item()
        td = td["next"]


def test_gym_truncates_at_horizon():
    env = gymnasium.make("sbrl/SDE2D-v0")
    env.reset(seed=0)
    flags = [env.step(np.zeros(1, dtype=np.float32))[3] for _ in range(100)]
    assert flags[-1] and not any(flags[:-1])


# -- bad input -------------------------------------------------------------------------------------
def test_wrong_action_shape_is_rejected():
    env = make("rocket", batch_size=4, seed=0)
    td = env.reset().set("action", torch.zeros(4, 13))
    with pytest.raises((ValueError, RuntimeError), match="action"):
        env.step(td)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_action_is_rejected(bad):
    env = make("cartpole", batch_size=3, seed=0)
    td = env.reset().set("action", torch.tensor([[0.0], [bad], [0.0]]))
    with pytest.raises(ValueError, match="action holds 1 non-finite"):
        env.step(td)
    genv = gymnasium.make("sbrl/Cartpole-v0").unwrapped
    genv.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        genv.step(np.array([bad], dtype=np.float32))


def test_non_finite_state_is_rejected():
    env = make("sde2d", batch_size=2, seed=0)
    with pytest.raises(ValueError, match="observation holds 1 non-finite"):
        env.reset(TensorDict({"observation": torch.tensor([[0.0, float("nan")], [0.0, 0.0]])}, [2]), set_state=True)
    with pytest.raises(ValueError, match="state holds"):
        make_system("sde2d").step(torch.tensor([[float("inf"), 0.0]]), torch.zeros(1, 1))


def test_wrong_state_size_in_public_functions():
    system = make_system("quadrotor")
    with pytest.raises(ValueError, match="last dimension must be 13"):
        system.step(torch.zeros(2, 12), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="last dimension must be 13"):
        system.safety_spec.unsafe_margin(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        gymnasium.make("sbrl/Quadrotor-v0").unwrapped.reset(options={"state": np.zeros(3)})


def test_unknown_names_and_bad_sizes():
    with pytest.raises(ValueError, match="unknown system 'pendulum'; known systems: sde2d, cartpole, rocket, quadrotor"):
        make("pendulum")
    with pytest.raises(ValueError, match="batch_size=-3 is invalid"):
        make("sde2d", batch_size=-3)
    with pytest.raises(TypeError, match=r"unknown override\(s\) \[.noize.\]"):
        make("sde2d", noize=0.1)
    with pytest.raises(ValueError, match="dt=-0.1 is invalid"):
        make("cartpole", dt=-0.1)
    with pytest.raises(gymnasium.error.Error):
        gymnasium.make("sbrl/Pendulum-v0")


def test_all_systems_are_registered():
    assert set(sbrl.envs.SYSTEMS) == set(SYSTEM_NAMES) == set(GYM_IDS)
    for env_id in GYM_IDS.values():
        assert env_id in gymnasium.registry


def test_global_seed_reproduces_envs_built_without_a_seed():
    runs = []
    for _ in range(2):
        torch.manual_seed(5)
        env = make("cartpole", batch_size=16)
        runs.append(env.rollout(30, fixed_policy(env), break_when_any_done=False)["next", "observation"])
    assert torch.equal(runs[0], runs[1])


@pytest.mark.parametrize("name", ["rocket", "quadrotor"])
def test_quaternion_stays_unit_norm(name):
    env = make(name, batch_size=64, seed=0)
    torch.manual_seed(0)
    td = env.rollout(env.horizon, break_when_any_done=False)  # uniformly random actions: tumbling
    q = td["next", "observation"][..., 6:10]
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(q.shape[:-1]), atol=1e-6, rtol=0)
    assert td["next", "observation"][..., 10:13].abs().max() > 1.0  # it really rotated
