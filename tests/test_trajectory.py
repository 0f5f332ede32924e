"""The trajectory planner and its tracker (sbrl.control.trajectory): known answers on small systems and the cartpole's step."""

import pytest
import torch

from sbrl.control import discrete_riccati
from sbrl.control.trajectory import TrajectoryTracker, hold_plan, noise_free_step, plan_trajectory, step_equilibrium, step_jacobians
from sbrl.envs import KnownModelEnv, make

F64 = torch.float64


def double_integrator(state, action):
    """Position and velocity, pushed by the action for 0.1 s."""
    return torch.stack((state[:, 0] + 0.1 * state[:, 1], state[:, 1] + 0.1 * action[:, 0]), dim=-1)


def pull_to_minus_one(state, action):
    return -(state[:, 0] + 1.0) ** 2 - 0.01 * state[:, 1] ** 2


def below_minus_half(state):
    return -0.5 - state[:, 0]  # positive inside the unsafe set {position <= -0.5}


def plan(**kwargs):
    return plan_trajectory(double_integrator, torch.tensor([1.0, 0.0]), 40, pull_to_minus_one, torch.tensor([-1.0]),
                           torch.tensor([1.0]), maxiter=300, **kwargs)


def test_the_plan_obeys_the_step_and_keeps_its_clearance_where_the_reward_pulls_into_the_unsafe_set():
    free = plan()
    kept = plan(unsafe_margin=below_minus_half, clearance=0.1)
    assert free.feasible and kept.feasible
    assert float(free.states[:, 0].min()) < -0.6                 # without the constraint the plan enters the unsafe set
    assert float(kept.states[1:, 0].min()) >= -0.4 - 1e-6        # with it, it stays 0.1 outside
    assert kept.min_clearance == pytest.approx(0.1, abs=1e-5)     # and goes as far as the constraint allows
    rolled = [kept.states[0]]
    for a in kept.actions:
        rolled.append(double_integrator(rolled[-1].unsqueeze(0), a.unsqueeze(0)).squeeze(0))
    assert torch.allclose(torch.stack(rolled), kept.states, atol=1e-5)


def test_step_jacobians_are_each_rows_jacobian():
    known = KnownModelEnv.from_env(make("cartpole"), batch_size=None, seed=0)
    step = noise_free_step(known)
    states, actions = torch.randn(5, 4, dtype=F64), torch.randn(5, 1, dtype=F64)
    ds, da = step_jacobians(step, states, actions)
    for k in range(5):
        js, ja = torch.autograd.functional.jacobian(lambda s, a: step(s.unsqueeze(0), a.unsqueeze(0)).squeeze(0), (states[k], actions[k]))
        assert torch.allclose(ds[k], js) and torch.allclose(da[k], ja)


def test_the_tracker_brings_a_perturbed_start_back_to_the_plan_where_the_plans_own_actions_do_not():
    nominal = plan(unsafe_margin=below_minus_half, clearance=0.1)
    tracker = TrajectoryTracker(double_integrator, nominal.states, nominal.actions, [10.0, 1.0], [0.1], [-1.0], [1.0])
    tracked = open_loop = nominal.states[0].float() + torch.tensor([0.3, -0.3])
    for t in range(40):
        tracked = double_integrator(tracked.unsqueeze(0).double(), tracker.act(t, tracked).unsqueeze(0).double()).squeeze(0).float()
        open_loop = double_integrator(open_loop.unsqueeze(0), nominal.actions[t : t + 1].float()).squeeze(0)
    target = nominal.states[-1].float()
    assert (tracked - target).norm() < 0.05 < 0.5 < (open_loop - target).norm()


def test_the_equilibrium_is_the_cartpoles_upright_rest_and_the_held_plan_rests_there_from_where_it_settles():
    step = noise_free_step(KnownModelEnv.from_env(make("cartpole"), batch_size=None, seed=0))
    s, a = step_equilibrium(step, torch.tensor([0.2, 0.05, 0.1, -0.1]), torch.tensor([0.5]))
    assert torch.allclose(s, torch.tensor([0.2, 0.0, 0.0, 0.0], dtype=F64), atol=1e-6)   # at rest upright, where the cart is
    assert abs(float(a)) < 1e-8
    assert float((step(s[None], a[None])[0] - s).abs().max()) < 1e-9
    states = torch.zeros(6, 4, dtype=F64)
    states[:, 1] = torch.tensor([1.0, 0.5, 0.2, 0.02, 0.01, 0.005])                     # the pole settles from step 3 on
    held, actions, k = hold_plan(step, states, torch.ones(5, 1, dtype=F64), 0.05, [3.0, torch.pi, 5.0, 5.0], [-20.0], [20.0])
    assert k == 3 and torch.equal(held[:3], states[:3]) and float(held[3:].abs().max()) < 1e-6 and float(actions[3:].abs().max()) < 1e-8
    drifting = states.clone()
    drifting[-1, 1] = 0.5                                                                 # settles, then falls off at the horizon's end
    held, _, k = hold_plan(step, drifting, torch.ones(5, 1, dtype=F64), 0.05, [3.0, torch.pi, 5.0, 5.0], [-20.0], [20.0])
    assert k == 3 and float(held[3:].abs().max()) < 1e-6                                  # held from where it settled, to the end
    unsettled = states.clone()
    unsettled[:, 1] = torch.linspace(1.0, 0.0, 6, dtype=F64)                              # still swinging at every step
    assert hold_plan(step, unsettled, torch.ones(5, 1, dtype=F64), 0.05, [3.0, torch.pi, 5.0, 5.0], [-20.0], [20.0])[2] is None
    returning = torch.zeros(9, 4, dtype=F64)
    returning[:, 1] = torch.tensor([1.0, 0.5, 0.01, 0.0, 0.6, 1.0, 0.3, 0.01, 0.0])    # upright at step 2, away, back at step 7
    settled, _, k_settled = hold_plan(step, returning, torch.ones(8, 1, dtype=F64), 0.05, [3.0, torch.pi, 5.0, 5.0], [-20.0], [20.0])
    first, _, k_first = hold_plan(step, returning, torch.ones(8, 1, dtype=F64), 0.05, [3.0, torch.pi, 5.0, 5.0], [-20.0], [20.0], first=True)
    assert (k_settled, k_first) == (7, 2)
    assert torch.equal(settled[4:6], returning[4:6]) and float(first[2:].abs().max()) < 1e-6   # only "first" drops the excursion


def test_a_held_tracker_uses_the_stationary_lqr_at_the_rest_point_and_keeps_it_past_the_plans_end():
    states, actions = torch.zeros(21, 2, dtype=F64), torch.zeros(20, 1, dtype=F64)
    states[:5, 0] = torch.linspace(1.0, 0.0, 5, dtype=F64)
    held = TrajectoryTracker(double_integrator, states, actions, [10.0, 1.0], [0.1], [-5.0], [5.0], hold_from=5)
    A, B = (j[0] for j in step_jacobians(double_integrator, states[:1], actions[:1]))
    gain, _ = discrete_riccati(A, B, torch.diag(torch.tensor([10.0, 1.0], dtype=F64)), torch.tensor([[0.1]], dtype=F64))
    assert held.hold_from == 5 and torch.allclose(held.gains[5:], gain.float().expand(15, 1, 2))
    plain = TrajectoryTracker(double_integrator, states, actions, [10.0, 1.0], [0.1], [-5.0], [5.0])
    assert plain.hold_from is None and not torch.allclose(plain.gains[-1], gain.float(), atol=1e-3)   # the plain one's ends with the horizon
    state = torch.tensor([0.3, 0.0])
    for t in range(60):                                                                   # three plans long: the hold keeps the rest
        state = double_integrator(state[None].double(), held.act(t, state)[None].double())[0].float()
    assert state.abs().max() < 1e-3
    restored = TrajectoryTracker.from_buffers(held.state_dict())
    assert restored.hold_from == 5 and torch.equal(restored.gains, held.gains)
    with pytest.raises(ValueError, match="hold_from=20 is invalid"):
        TrajectoryTracker(double_integrator, states, actions, [10.0, 1.0], [0.1], [-5.0], [5.0], hold_from=20)


def test_the_noise_free_step_is_the_systems_and_the_models_own():
    real = make("rocket", seed=0)
    known = KnownModelEnv.from_env(real, batch_size=None, seed=0)
    state = real.safety_spec.sample_initial(4, torch.Generator().manual_seed(0))
    action = torch.rand(4, 3) * 40 - 20
    step = noise_free_step(known)
    stepped = step(state.double(), action.double())
    assert stepped.dtype == torch.float64
    assert torch.allclose(stepped.float(), real.system.step(state, action, noise=False), atol=1e-5)  # with the quaternion renormalised
    assert torch.allclose(stepped[:, 6:10].norm(dim=-1), torch.ones(4, dtype=torch.float64))


def test_bad_planner_and_tracker_inputs_are_rejected_with_the_value():
    with pytest.raises(ValueError, match="clearance=-0.5"):
        plan(unsafe_margin=below_minus_half, clearance=-0.5)
    with pytest.raises(ValueError, match="guess has shapes"):
        plan(guess=(torch.zeros(3, 2), torch.zeros(2, 1)))
    with pytest.raises(ValueError, match="low <= high"):
        plan_trajectory(double_integrator, torch.zeros(2), 5, pull_to_minus_one, torch.tensor([1.0]), torch.tensor([-1.0]))
    with pytest.raises(ValueError, match="action_weights > 0"):
        TrajectoryTracker(double_integrator, torch.zeros(3, 2), torch.zeros(2, 1), [1.0, 1.0], [0.0], [-1.0], [1.0])
    with pytest.raises(TypeError, match="must be an SDEModelEnv"):
        noise_free_step(make("sde2d"))
