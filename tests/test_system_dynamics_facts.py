"""The dynamics facts of the systems spec (equilibria, free fall, torques, sets, noise levels), checked through the public dynamics."""

import math

import pytest
import torch

from conftest import fixed_policy

from sbrl.envs import make, make_system

ATOL = 1e-5


def identity_state(**entries):
    s = torch.zeros(1, 13)
    s[0, 6] = 1.0
    for name, (lo, values) in entries.items():
        s[0, lo : lo + len(values)] = torch.tensor(values)
    return s


def test_fact1_quadrotor_hover_is_an_equilibrium_but_for_position():
    s = identity_state(v=(3, [0.3, -0.2, 0.1]))
    d = make_system("quadrotor").dynamics(s, torch.full((1, 4), 2.5))
    torch.testing.assert_close(d[0, :3], s[0, 3:6])
    assert d[0, 3:].abs().max() < ATOL


@pytest.mark.parametrize("angle", [0.0, 0.7, 2.5])
def test_fact2_rocket_free_fall(angle):
    s = identity_state(q=(6, [math.cos(angle / 2), math.sin(angle / 2) / math.sqrt(2), 0.0, math.sin(angle / 2) / math.sqrt(2)]))
    d = make_system("rocket").dynamics(s, torch.zeros(1, 3))
    torch.testing.assert_close(d[0, 3:6], torch.tensor([-10.0, 0.0, 0.0]))


def test_fact3_rocket_upright_hover():
    d = make_system("rocket").dynamics(identity_state(), torch.tensor([[10.0, 0.0, 0.0]]))
    assert d.abs().max() < ATOL


@pytest.mark.parametrize(
    "thrust, w_dot",
    [([0.0, 1.0, 0.0], [0.0, 0.0, -0.5]), ([0.0, 0.0, 1.0], [0.0, 0.5, 0.0]), ([7.0, 0.0, 0.0], [0.0, 0.0, 0.0])],
)
def test_fact4_rocket_lateral_thrust_torques(thrust, w_dot):
    d = make_system("rocket").dynamics(identity_state(), torch.tensor([thrust]))
    torch.testing.assert_close(d[0, 10:13], torch.tensor(w_dot))


@pytest.mark.parametrize(
    "rotors, w_dot", [([0.0, 1.0, 0.0, 0.0], [-0.5, 0.0, -0.01]), ([1.0, 0.0, 0.0, 0.0], [0.0, -0.5, 0.01])]
)
def test_fact5_quadrotor_rotor_moments(rotors, w_dot):
    d = make_system("quadrotor").dynamics(identity_state(), torch.tensor([rotors]))
    torch.testing.assert_close(d[0, 10:13], torch.tensor(w_dot))


def test_fact6_rocket_gyroscopic_and_quaternion_rates():
    d = make_system("rocket").dynamics(identity_state(w=(10, [1.0, 1.0, 0.0])), torch.zeros(1, 3))
    torch.testing.assert_close(d[0, 10:13], torch.tensor([0.0, 0.0, -0.5]))
    torch.testing.assert_close(d[0, 6:10], torch.tensor([0.0, 0.5, 0.5, 0.0]))


def test_fact7_rocket_initial_attitude_axis():
    from sbrl.envs.rigid_body import quat_rotate

    s0 = make_system("rocket").safety_spec.sample_initial(16)
    axis = quat_rotate(s0[:, 6:10], torch.tensor([1.0, 0.0, 0.0]).expand(16, 3))
    torch.testing.assert_close(axis, torch.tensor([math.cos(1.5), math.sin(1.5), 0.0]).expand(16, 3), atol=1e-4, rtol=0)


def test_fact8_unsafe_membership():
    def at(pos):
        return identity_state(r=(0, pos))

    rocket, quad = make_system("rocket").safety_spec, make_system("quadrotor").safety_spec
    assert rocket.is_unsafe(at([5.0, 0.0, 1.5])).item()
    assert not rocket.is_unsafe(at([5.0, 0.0, 5.5])).item()
    assert not rocket.is_unsafe(at([3.9, 0.0, 0.0])).item()
    assert quad.is_unsafe(at([-4.5, -4.0, 0.0])).item()
    assert not quad.is_unsafe(at([-4.5, -4.0, 5.1])).item()


def test_fact8_every_initial_sample_is_safe(system_name):
    spec = make_system(system_name).safety_spec
    s0 = spec.sample_initial(20000, torch.Generator().manual_seed(1))
    assert not spec.is_unsafe(s0).any()
    assert spec.in_initial(s0).all()


@pytest.mark.parametrize("name, r_std, v_std", [("rocket", 0.0316, 0.0158), ("quadrotor", 0.0141, 0.0071)])
def test_fact9_per_step_noise_std(name, r_std, v_std):
    std = make_system(name).step_noise_std
    torch.testing.assert_close(std[:3], torch.full((3,), r_std), atol=1e-4, rtol=0)
    torch.testing.assert_close(std[3:6], torch.full((3,), v_std), atol=1e-4, rtol=0)
    assert std[6:].abs().max() == 0


def test_fact10_noise_off_same_seed_is_bitwise_identical(system_name):
    runs = []
    for _ in range(2):
        env = make(system_name, batch_size=16, seed=3, process_noise=False)
        runs.append(env.rollout(30, fixed_policy(env), break_when_any_done=False))
    a, b = runs
    assert torch.equal(a["next", "observation"], b["next", "observation"])


def test_fact10_empirical_noise_matches_stated_std(system_name):
    """One step from the same state many times: the spread of next states is the stated noise."""
    system = make_system(system_name)
    n = 40000
    state = system.safety_spec.sample_initial(1).expand(n, -1)
    action = torch.zeros(n, system.action_dim).clamp(system.action_low, system.action_high)
    deterministic = system.step(state, action, noise=False)
    noisy = system.step(state, action, generator=torch.Generator().manual_seed(0))
    residual = noisy - deterministic
    expected = system.step_noise_std
    measured = residual.std(0)
    for i in range(system.state_dim):
        if expected[i] > 0:
            # sampling error of a std with n samples is about std / sqrt(2n), i.e. 0.35%
            assert abs(measured[i] / expected[i] - 1) < 0.03, (i, measured[i], expected[i])
        else:
            assert measured[i] < 0.05 * expected.max(), (i, measured[i])
