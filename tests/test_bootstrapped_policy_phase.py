"""The bootstrapped policy phase: TD(lambda) returns, the value loss, the policy loss with a value, and the stepper."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.envs import KnownModelEnv, make
from sbrl.modules import DeterministicPolicy, SoftBarrier, make_value_network
from sbrl.objectives import BarrierLoss, ImaginedValueLoss, SoftBarrierPolicyLoss, lambda_returns
from sbrl.trainers.model_phase import collect_transitions
from sbrl.trainers.policy_phase import fit_policy
from sbrl.trainers.soft_barrier_stepper import PhaseSizes, SoftBarrierStepper


def linear_value(weight: float):
    return lambda states: weight * states.sum(-1, keepdim=True)


def test_lambda_returns_match_their_definition():
    torch.manual_seed(0)
    reward, nxt = torch.randn(3, 4), torch.randn(3, 4, 2)
    v = linear_value(0.5)
    gamma = 0.9
    # lambda = 0: one-step targets r_t + gamma V(s_{t+1})
    one_step = lambda_returns(v, reward, nxt, gamma, 0.0).squeeze(-1)
    torch.testing.assert_close(one_step, reward + gamma * v(nxt).squeeze(-1))
    # lambda = 1: the discounted sum to the end, bootstrapped by the last state's value
    full = lambda_returns(v, reward, nxt, gamma, 1.0).squeeze(-1)
    discount = gamma ** torch.arange(4.0)
    expected0 = (reward * discount).sum(-1) + gamma**4 * v(nxt[:, -1]).squeeze(-1)
    torch.testing.assert_close(full[:, 0], expected0)
    # lambda in between: G_t = r_t + gamma ((1 - lambda) V(s_{t+1}) + lambda G_{t+1})
    lam = 0.7
    mixed = lambda_returns(v, reward, nxt, gamma, lam).squeeze(-1)
    g = reward[:, -1] + gamma * v(nxt[:, -1]).squeeze(-1)
    torch.testing.assert_close(mixed[:, -1], g)
    for t in (2, 1, 0):
        g = reward[:, t] + gamma * ((1 - lam) * v(nxt[:, t]).squeeze(-1) + lam * g)
        torch.testing.assert_close(mixed[:, t], g)


def test_value_loss_learns_the_discounted_value_of_a_constant_reward():
    """r = -1 at every step: the fixed point of its own TD(lambda) targets is V = -1 / (1 - gamma) = -10."""
    torch.manual_seed(0)
    model = KnownModelEnv.from_env(make("sde2d"), seed=0)
    value = make_value_network(model, hidden=16, depth=1)
    loss = ImaginedValueLoss(value, gamma=0.9, lmbda=0.9)
    opt = torch.optim.Adam(value.parameters(), lr=1e-2)
    for _ in range(400):
        states = model.safety_spec.sample_state_space(64 * 6).reshape(64, 6, 2)
        traj = TensorDict(
            {"observation": states[:, :-1], "next": {"observation": states[:, 1:], "reward": -torch.ones(64, 5, 1)}}, [64, 5]
        )
        opt.zero_grad()
        loss(traj)["loss_value"].backward()
        opt.step()
    probe = value.module(model.safety_spec.sample_state_space(256))
    assert float((probe.detach() + 10).abs().max()) < 0.5


def test_value_loss_rejects_bad_inputs():
    model = KnownModelEnv.from_env(make("sde2d"), seed=0)
    value = make_value_network(model, hidden=8, depth=1)
    with pytest.raises(ValueError, match="gamma < 1"):
        ImaginedValueLoss(value, gamma=1.0)
    with pytest.raises(TypeError, match="ValueOperator"):
        ImaginedValueLoss(torch.nn.Linear(2, 1), gamma=0.9)
    loss = ImaginedValueLoss(value, gamma=0.9)
    with pytest.raises(ValueError, match="time dimension"):
        loss(TensorDict({"observation": torch.zeros(2)}, []))
    bad = TensorDict({"observation": torch.zeros(4, 3, 2), "next": {"observation": torch.full((4, 3, 2), float("nan")), "reward": torch.zeros(4, 3, 1)}}, [4, 3])
    with pytest.raises(ValueError, match="non-finite"):
        loss(bad)
    with pytest.raises(Exception, match="next_observation"):
        loss(TensorDict({"observation": torch.zeros(4, 3, 2)}, [4, 3]))


def _pieces(horizon=5, gamma=0.95):
    real = make("sde2d", batch_size=8, seed=0)
    model = KnownModelEnv.from_env(real, seed=0)
    policy = DeterministicPolicy.from_env(real, hidden=8)
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=8)
    value = make_value_network(model, hidden=8, depth=1)
    loss = SoftBarrierPolicyLoss(policy, barrier, model, horizon=horizon, gamma=gamma, value_network=value)
    return real, model, policy, barrier, value, loss


def test_policy_loss_with_a_value_moves_only_the_policy_and_scales_by_the_effective_horizon():
    real, model, policy, barrier, value, loss = _pieces(horizon=5, gamma=0.95)
    out = loss(TensorDict({"observation": real.safety_spec.sample_initial(16)}, [16]))
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    assert all(p.grad is not None for p in policy.parameters())
    assert all(p.grad is None for p in value.parameters()) and all(p.requires_grad for p in value.parameters())
    assert loss.effective_horizon() == pytest.approx(20.0)  # min(T = 50, 1 / (1 - 0.95))
    with pytest.raises(ValueError, match="gamma < 1"):
        SoftBarrierPolicyLoss(policy, barrier, model, gamma=1.0, value_network=value)


def test_bootstrapped_return_depends_on_the_value():
    """The same rollout scores higher under a more optimistic value: the bootstrap is in the objective."""
    real, model, policy, barrier, value, loss = _pieces()
    start = TensorDict({"observation": real.safety_spec.sample_initial(8, torch.Generator().manual_seed(1))}, [8])
    returns = []
    for bias in (0.0, 5.0):
        with torch.no_grad():
            value.module.mlp[-1].bias.fill_(bias)
        model.rng.manual_seed(0)
        returns.append(float(loss(start)["loss_return"]))
    assert returns[1] < returns[0]


def test_fit_policy_trains_the_value_after_each_step_and_checks_its_pieces():
    real, model, policy, barrier, value, loss = _pieces()
    value_loss = ImaginedValueLoss(value, gamma=loss.gamma, lmbda=loss.lmbda)
    before = [p.detach().clone() for p in value.parameters()]
    popt, vopt = torch.optim.Adam(policy.parameters(), lr=1e-3), torch.optim.Adam(value.parameters(), lr=1e-3)
    out = fit_policy(loss, popt, 3, 8, value_loss=value_loss, value_optimizer=vopt)
    assert "value/loss_value" in out
    assert any(not torch.equal(a, b) for a, b in zip(before, value.parameters()))
    with pytest.raises(ValueError, match="value_network"):
        fit_policy(loss, popt, 1, 8)  # a value network without its loss
    other = ImaginedValueLoss(make_value_network(model, hidden=8, depth=1), gamma=0.95)
    with pytest.raises(ValueError, match="same ValueOperator"):
        fit_policy(loss, popt, 1, 8, value_loss=other, value_optimizer=vopt)


def test_bootstrapped_stepper_carries_the_value_in_its_state_and_checks_its_config():
    real, model, policy, barrier, value, loss = _pieces()
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(collect_transitions(real, 400))
    sizes = PhaseSizes(barrier_steps=2, policy_steps=3, policy_batch_size=8, imagined_episodes=4,
                       policy_bootstrap=True, policy_initial_share=0.5, policy_replay_share=0.25)
    value_loss = ImaginedValueLoss(value, gamma=loss.gamma, lmbda=loss.lmbda)
    stepper = SoftBarrierStepper(None, BarrierLoss(barrier, model, policy), loss, rb, sizes, seed=0, value_loss=value_loss)
    metrics = stepper.step(None, None)
    assert "policy/value/loss_value" in metrics.keys()
    state = stepper.state_dict()
    assert "value_loss" in state and "value_optimizer" in state
    assert set(state["value_loss"]) >= {f"value_network.{k}" for k in value.state_dict()}
    with pytest.raises(ValueError, match="policy_bootstrap"):
        SoftBarrierStepper(None, BarrierLoss(barrier, model, policy), loss, rb, PhaseSizes(), seed=0)
    with pytest.raises(ValueError, match="need policy_bootstrap=true"):
        PhaseSizes(policy_initial_share=0.5)
    with pytest.raises(ValueError, match="at most 1"):
        PhaseSizes(policy_bootstrap=True, policy_initial_share=0.8, policy_replay_share=0.5)
