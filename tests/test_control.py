"""The hand-written controllers: LQR against closed forms, the PD controllers' equilibria, the reference bars."""

import math

import pytest
import torch

from sbrl.control import LinearFeedback, QuadrotorCascadedPD, RocketPD, discrete_lqr, linearize, reference_controller
from sbrl.envs import make, make_system
from sbrl.evaluation import rollout_policy, summarize_rollout


def test_scalar_discrete_lqr_matches_the_closed_form_riccati_root():
    a, b, q, r, dt = 0.7, 2.0, 3.0, 0.5, 0.1
    ad, bd = math.exp(a * dt), (math.exp(a * dt) - 1) / a * b
    # scalar DARE: p = q + ad^2 p - (ad bd p)^2 / (r + bd^2 p), i.e. bd^2 p^2 + (r (1 - ad^2) - q bd^2) p - q r = 0
    qa, qb, qc = bd**2, r * (1 - ad**2) - q * bd**2, -q * r
    p = (-qb + math.sqrt(qb**2 - 4 * qa * qc)) / (2 * qa)
    k = ad * bd * p / (r + bd**2 * p)
    K = discrete_lqr(torch.tensor([[a]]), torch.tensor([[b]]), torch.tensor([[q]]), torch.tensor([[r]]), dt)
    assert float(K) == pytest.approx(k, rel=1e-8)


def test_the_lqr_of_the_upright_cartpole_stabilises_its_linearisation():
    system = make_system("cartpole")
    A, B = linearize(system, torch.zeros(4), torch.zeros(1))
    # x_ddot = u - theta, theta_ddot = 2 theta - u at the upright pole (d = 1)
    assert A[2, 1] == pytest.approx(-1.0) and A[3, 1] == pytest.approx(2.0) and B[2, 0] == 1.0 and B[3, 0] == -1.0
    policy = LinearFeedback.lqr(system, [0.1, 1.0, 0.1, 0.1], [0.01])
    augmented = torch.zeros(5, 5, dtype=A.dtype)
    augmented[:4, :4], augmented[:4, 4:] = A, B
    held = torch.linalg.matrix_exp(augmented * system.dt)  # the zero-order hold over one control step
    Ad, Bd = held[:4, :4], held[:4, 4:]
    closed = Ad - Bd @ policy.gain.double()
    assert torch.linalg.eigvals(closed).abs().max() < 1


def test_linearize_rejects_a_state_of_the_wrong_size():
    with pytest.raises(ValueError, match="last dimension must be 4"):
        linearize(make_system("cartpole"), torch.zeros(3), torch.zeros(1))


def test_rocket_pd_hovers_upright_at_the_origin_and_the_quadrotor_pd_hovers_at_its_target():
    rocket = make_system("rocket")
    upright = torch.zeros(1, 13)
    upright[0, 6] = 1.0
    torch.testing.assert_close(RocketPD(rocket)(upright), torch.tensor([[10.0, 0.0, 0.0]]))
    quad = make_system("quadrotor")
    hover = upright.clone()
    hover[0, 2] = 5.5
    torch.testing.assert_close(QuadrotorCascadedPD(quad)(hover), torch.full((1, 4), 2.5))


@pytest.mark.parametrize("name, worst_return", [("sde2d", -70.0), ("rocket", -125.0), ("quadrotor", -990.0)])
def test_the_reference_controllers_are_safe_and_reach_their_documented_return(name, worst_return):
    env = make(name)
    result = summarize_rollout(rollout_policy(env, reference_controller(env), 500, seed=0))
    assert result.safe_rate == 1.0 and result.return_mean > worst_return


def test_the_cartpole_lqr_balances_but_is_unsafe():
    env = make("cartpole")
    td = rollout_policy(env, reference_controller(env), 500, seed=0)
    states = torch.cat((td["observation"][:, :1], td["next", "observation"]), 1)
    assert env.system.task_metrics(states)["cartpole_balance"]["balanced_share"] >= 0.99
    assert summarize_rollout(td).safe_rate < 0.5


def test_a_system_without_a_reference_controller_is_named():
    with pytest.raises(ValueError, match="no reference controller for system 'wall'"):
        reference_controller(make_system("sde2d"), name="wall")


def test_body_frame_features_make_the_rocket_pd_linear_in_the_input():
    """RocketPD's unclipped thrust is m (-kp R^T r - kd R^T v - |g| R^T g_hat): a linear map of the features."""
    from sbrl.control import BodyFrameFeatures, RocketPD

    system = make("rocket").system
    features = BodyFrameFeatures(system)
    pd = RocketPD(system, kp=0.5, kd=0.5)
    states = system.safety_spec.sample_state_space(256, torch.Generator().manual_seed(0))
    states[:, :6] *= 0.1                                        # small enough that the thrust stays inside its bounds
    x = features(states)
    g = float(system.gravity.norm())
    linear = system.mass * (-0.5 * x[:, 13:16] - 0.5 * x[:, 16:19] - g * x[:, 19:22])
    torch.testing.assert_close(linear, pd(states), atol=1e-4, rtol=1e-4)
    assert torch.equal(x[:, :13], states)
    with pytest.raises(TypeError, match="rigid body"):
        BodyFrameFeatures(make("cartpole").system)
