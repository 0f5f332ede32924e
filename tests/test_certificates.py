"""The data-only bound against a known answer with a deliberately wrong model, and the Lipschitz grid check."""

import math

import pytest
import torch
from tensordict.nn import TensorDictModule

from sbrl.certificates import alive_mask, barrier_lipschitz, data_only_bound, grid_check, model_error_term
from sbrl.control import reference_controller
from sbrl.envs import Box, KnownModelEnv, NormReward, Point, SafetySpec, SDEModelEnv, make
from sbrl.modules import BrownianMotionWithDrift, SoftBarrier
from sbrl.objectives import BarrierLoss
from sbrl.trainers.barrier_phase import fit_barrier


def zero_policy():
    return TensorDictModule(lambda obs: torch.zeros_like(obs), in_keys=["observation"], out_keys=["action"])


def _runs(env, policy, episodes, seed):
    env.rng.manual_seed(seed)
    start = env.safety_spec.sample_initial(episodes, env.rng)
    with torch.no_grad():
        return env.imagine(policy, start, env.horizon)


@pytest.mark.slow
def test_data_only_bound_stays_valid_with_a_wrong_model_where_the_uncorrected_bound_does_not():
    """Brownian motion with drift -1 from x = -1 (Su = [0, inf)); the model's drift is -2, so it believes the system safer.

    The truth (Monte Carlo, 20,000 paths of the 0.1 s Euler chain) is about 0.91; a barrier fitted
    on the wrong model certifies more than that. The model-error term from 200 held-out real runs
    brings the bound below the truth.
    """
    spec = SafetySpec(1, Point([-1.0]), Box([0.0], [math.inf], sample_high=[1.0]), Box([-4.0], [1.0]), NormReward((0,)))
    kwargs = dict(dt=0.1, horizon=100, batch_size=None)
    real = SDEModelEnv(BrownianMotionWithDrift(-1.0, 1.0), spec, [-1.0], [1.0], seed=1, **kwargs)
    wrong = SDEModelEnv(BrownianMotionWithDrift(-2.0, 1.0), spec, [-1.0], [1.0], seed=0, **kwargs)
    policy = zero_policy()
    truth_runs = _runs(real, policy, 20_000, seed=2)
    truth = 1.0 - float((truth_runs.get(("next", "cost")).squeeze(-1).amax(-1) > 0).float().mean())
    barrier = SoftBarrier.from_spec(spec)
    generator = torch.Generator().manual_seed(0)
    fit_barrier(BarrierLoss(barrier, wrong, policy, seed=0), lambda step: spec.sample_state_space(256, generator), steps=800)
    held_out = _runs(real, policy, 200, seed=3)
    result = data_only_bound(wrong, policy, barrier, held_out, seed=0)
    assert 0.8 < truth < 0.92
    assert result.uncorrected > truth        # the wrong model's own certificate is false for the real system
    assert result.model_error["epsilon"] > 0
    assert 0 < result.bound <= truth         # corrected: valid, and not vacuous here
    # the same barrier under the right model: a smaller correction
    right = SDEModelEnv(BrownianMotionWithDrift(-1.0, 1.0), spec, [-1.0], [1.0], seed=0, **kwargs)
    assert model_error_term(barrier, right, held_out).epsilon < result.model_error["epsilon"]


def test_model_error_term_counts_only_the_steps_before_su_and_rejects_bad_input():
    real = make("sde2d")
    model = KnownModelEnv.from_env(real, seed=0)
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=8)
    runs = _runs(model, reference_controller(real), 10, seed=0)
    mask = torch.ones(10, runs.shape[1], dtype=torch.bool)
    mask[:, 50:] = False
    assert model_error_term(barrier, model, runs, mask=mask).transitions == 500
    cost = torch.zeros(2, 5, 1)
    cost[0, 2] = 1.0
    stopped = alive_mask(runs[:2, :5].set(("next", "cost"), cost))
    assert stopped.tolist() == [[True, True, True, False, False], [True] * 5]
    with pytest.raises(ValueError, match="confidence"):
        model_error_term(barrier, model, runs, confidence=1.5)
    with pytest.raises(ValueError, match="lack the key"):
        model_error_term(barrier, model, runs.exclude("action"))
    with pytest.raises(ValueError, match="episodes, T"):
        data_only_bound(model, reference_controller(real), barrier, runs.reshape(-1))


def test_barrier_lipschitz_bounds_its_gradient():
    torch.manual_seed(0)
    barrier = SoftBarrier.from_spec(make("sde2d").safety_spec, hidden=16)
    x = make("sde2d").safety_spec.sample_state_space(4096).requires_grad_(True)
    (grad,) = torch.autograd.grad(barrier.value(x).sum(), x)
    assert float(grad.norm(dim=-1).max()) <= barrier_lipschitz(barrier)


def test_grid_check_certifies_bounds_no_sample_beats_and_refuses_other_dimensions():
    """The certified values bound what 100,000 random states of each set show, and the grid's own values."""
    real = make("sde2d")
    model = KnownModelEnv.from_env(real, seed=0)
    policy = reference_controller(real)
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=16)
    fit_barrier(BarrierLoss(barrier, model, policy, seed=0), lambda step: real.safety_spec.sample_state_space(256), steps=100)
    check = grid_check(model, policy, barrier, per_side=101)
    spec = real.safety_spec
    with torch.no_grad():
        assert float(barrier.value(spec.sample_initial(100_000)).max()) <= check.eta_certified
        assert float(barrier.value(spec.sample_unsafe(100_000)).min()) >= check.lam_u_certified
        loss = BarrierLoss(barrier, model, policy)
        increase, _, outside = loss.increase(spec.sample_state_space(100_000))
        assert float(increase[outside].max()) <= check.c_certified
    assert check.eta_certified >= check.eta_grid and check.lam_u_certified <= check.lam_u_grid
    worst = torch.tensor([check.worst_state])
    with torch.no_grad():
        assert float(loss.increase(worst)[0]) == pytest.approx(check.increase_max_grid, abs=1e-6)
    assert check.holds["supermartingale"] == (check.c_certified * check.horizon <= check.tolerance)
    assert (check.ville_certified is None) == (not check.holds["supermartingale"])
    checked = grid_check(model, policy, barrier, per_side=11, eta=check.eta_grid, lam_u=0.0)
    assert checked.holds["initial"] is False and checked.holds["unsafe"] is True
    with pytest.raises(ValueError, match="2-D"):
        grid_check(KnownModelEnv.from_env(make("cartpole")), None, SoftBarrier.from_spec(make("cartpole").safety_spec))
    with pytest.raises(ValueError, match="per_side"):
        grid_check(model, policy, barrier, per_side=1)
