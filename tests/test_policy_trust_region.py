"""The policy phase's trust region: an update shrunk until the policy's action at the real states changes little."""

import copy

import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.envs import SDEModelEnv, make
from sbrl.modules import DeterministicPolicy, NeuralSDE, NeuralSDEEnsemble, SoftBarrier
from sbrl.objectives import BarrierLoss, SDEModelLoss, SoftBarrierPolicyLoss
from sbrl.trainers import PhaseSizes, SoftBarrierStepper, collect_transitions
from sbrl.trainers.policy_phase import action_change, shrink_update


def _moved_policy(shift):
    torch.manual_seed(0)
    policy = DeterministicPolicy.from_env(make("sde2d"), hidden=8)
    before = copy.deepcopy(policy.state_dict())
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(shift * torch.randn_like(p))
    return policy, before, torch.randn(256, 2), torch.full((1,), 2.0)


def test_an_update_within_the_region_is_kept_whole():
    policy, before, states, half = _moved_policy(0.01)
    after = copy.deepcopy(policy.state_dict())
    out = shrink_update(policy, before, lambda: action_change(policy, before, states, half), limit=1.0)
    assert out["step_scale"] == 1.0 and out["measure"] == out["measure_limited"] > 0
    for name, p in policy.state_dict().items():
        torch.testing.assert_close(p, after[name])


def test_an_update_beyond_the_region_is_shrunk_along_itself_until_it_fits():
    policy, before, states, half = _moved_policy(0.5)
    after = {k: v.clone() for k, v in policy.state_dict().items()}
    full = action_change(policy, before, states, half)
    out = shrink_update(policy, before, lambda: action_change(policy, before, states, half), limit=full / 10)
    assert out["measure"] == pytest.approx(full)
    assert out["measure_limited"] <= full / 10 < out["measure"]
    assert out["measure_limited"] == pytest.approx(action_change(policy, before, states, half))
    alpha = out["step_scale"]
    assert 0 < alpha < 1 and (1 / alpha).is_integer()        # halved a whole number of times
    for name, p in policy.named_parameters():
        torch.testing.assert_close(p.detach(), before[name] + alpha * (after[name] - before[name]))


def test_an_update_that_cannot_fit_is_dropped():
    policy, before, states, half = _moved_policy(0.5)
    out = shrink_update(policy, before, lambda: action_change(policy, before, states, half), limit=1e-12, halvings=2)
    assert out["step_scale"] == 0.0 and out["measure_limited"] == 0.0
    for name, p in policy.named_parameters():
        torch.testing.assert_close(p.detach(), before[name])
    with pytest.raises(ValueError, match="limit=-1.0 is invalid"):
        shrink_update(policy, before, lambda: 0.0, limit=-1.0)
    with pytest.raises(ValueError, match="policy_max_action_change"):
        PhaseSizes(policy_max_action_change=-1.0)


@pytest.mark.parametrize("max_change", [0.0, 1e-3])
def test_the_loop_logs_the_action_change_and_limits_it_with_the_region(max_change):
    real = make("sde2d", batch_size=8, seed=0)
    torch.manual_seed(0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
    policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    batch = collect_transitions(real, 800)
    rb.extend(batch)
    sizes = PhaseSizes(model_steps=5, barrier_steps=5, policy_steps=5, policy_batch_size=4, imagined_episodes=4,
                       policy_lr=0.05, policy_max_action_change=max_change)
    stepper = SoftBarrierStepper(SDEModelLoss(model.sde, dt=model.dt), BarrierLoss(barrier, model, policy),
                                 SoftBarrierPolicyLoss(policy, barrier, model, horizon=5), rb, sizes, seed=0)
    metrics = stepper.step(None, batch)
    assert float(metrics["policy/action_change"]) > 1e-3
    if max_change:
        assert float(metrics["policy/action_change_limited"]) <= max_change and 0 <= float(metrics["policy/step_scale"]) < 1
    else:
        assert "policy/step_scale" not in metrics.keys()


def test_the_model_region_keeps_the_imagined_disagreement_from_rising():
    """policy_max_disagreement_rise=0: the update kept leads where the ensemble disagrees no more than before, read with common noise."""
    real = make("sde2d", batch_size=8, seed=0)
    torch.manual_seed(0)
    model = SDEModelEnv.from_env(real, NeuralSDEEnsemble(2, 1, members=3, hidden=16, depth=1), batch_size=None, seed=0)
    policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    batch = collect_transitions(real, 800)
    rb.extend(batch)
    sizes = PhaseSizes(model_steps=20, barrier_steps=5, policy_steps=10, policy_batch_size=4, imagined_episodes=4,
                       policy_lr=0.1, policy_max_disagreement_rise=0.0)
    stepper = SoftBarrierStepper(SDEModelLoss(model.sde, dt=model.dt), BarrierLoss(barrier, model, policy),
                                 SoftBarrierPolicyLoss(policy, barrier, model, horizon=5), rb, sizes, seed=0)
    metrics = {k: float(v) for k, v in stepper.step(None, batch).items()}
    assert metrics["policy/disagreement_update"] > metrics["policy/disagreement_before"]   # the whole update would have raised it
    assert metrics["policy/disagreement_after"] <= metrics["policy/disagreement_before"]
    assert 0 <= metrics["policy/step_scale"] < 1
    with pytest.raises(ValueError, match="policy_max_disagreement_rise=-0.1 is invalid"):
        PhaseSizes(policy_max_disagreement_rise=-0.1)
    single = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=None, seed=0)
    with pytest.raises(ValueError, match="needs an ensemble model"):
        SoftBarrierStepper(SDEModelLoss(single.sde, dt=single.dt), BarrierLoss(barrier, single, policy),
                           SoftBarrierPolicyLoss(policy, barrier, single, horizon=5), rb, sizes, seed=0)
