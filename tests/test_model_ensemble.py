"""The neural SDE ensemble: batched members, bootstrap, member sampling, pessimism, early stopping."""

import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.control import reference_controller
from sbrl.envs import SDEModelEnv, make
from sbrl.modules import EnsembleLinear, NeuralSDE, NeuralSDEEnsemble, SoftBarrier
from sbrl.objectives import SDEModelLoss
from sbrl.objectives.common import supermartingale_increase
from sbrl.modules import GaussianExpectation
from sbrl.stats import gaussian_nll
from sbrl.trainers import collect_transitions, fit_model


def _data(name="sde2d", frames=2000, seed=0):
    real = make(name, batch_size=20, seed=seed)
    rb = ReplayBuffer(storage=LazyTensorStorage(frames))
    rb.extend(collect_transitions(real, frames, policy=reference_controller(real)))
    return real, rb


def test_members_are_evaluated_in_one_call_per_layer_and_differ():
    torch.manual_seed(0)
    sde = NeuralSDEEnsemble(2, 1, members=5, hidden=16, depth=2)
    calls = []
    for layer in sde.modules():
        if isinstance(layer, EnsembleLinear):
            layer.register_forward_hook(lambda *args: calls.append(1))
    layers = sum(isinstance(m, EnsembleLinear) for m in sde.modules())
    s, a = torch.randn(64, 2), torch.randn(64, 1)
    f = sde.member_drift(s, a)
    sde.member_diffusion(s)
    assert f.shape == (5, 64, 2) and len(calls) == layers    # each layer once, for all 5 members
    assert all(not torch.allclose(f[0], f[k]) for k in range(1, 5))
    torch.testing.assert_close(sde.drift(s, a), f.mean(0))  # unassigned: the members' mean
    with pytest.raises(ValueError, match="member indices"):
        with sde.assigned(torch.full((64,), 5)):
            pass
    with pytest.raises(ValueError, match="batch shape"):
        with sde.assigned(torch.zeros(3, dtype=torch.long)):
            sde.drift(s, a)


def test_each_member_fits_its_own_bootstrap_of_the_data():
    """Two members started identical stay identical without the bootstrap and part with it."""
    real, rb = _data()
    spreads = {}
    for bootstrap in (False, True):
        torch.manual_seed(0)
        sde = NeuralSDEEnsemble(2, 1, members=2, hidden=16, depth=1)
        with torch.no_grad():
            for p in sde.parameters():
                if p.dim() == 3:
                    p[1].copy_(p[0])
        loss = SDEModelLoss(sde, dt=real.system.dt, bootstrap=bootstrap)
        result = fit_model(loss, rb, steps=60, batch_size=128)
        with torch.no_grad():
            f = sde.member_drift(rb[:256]["observation"], torch.zeros(256, 1))
        spreads[bootstrap] = float((f[0] - f[1]).abs().max())
        assert result.nll[-1] < result.nll[0]
    assert spreads[False] == 0.0 and spreads[True] > 1e-3


def test_member_sampling_rollouts_are_reproducible_from_their_seed():
    torch.manual_seed(0)
    real = make("sde2d")
    sde = NeuralSDEEnsemble(2, 1, members=4, hidden=16, depth=1)
    policy = reference_controller(real)
    start = real.safety_spec.sample_initial(32, torch.Generator().manual_seed(0))
    runs = {}
    for sampling in ("trajectory", "step"):
        for seed in (0, 0, 1):
            env = SDEModelEnv.from_env(real, sde, batch_size=None, seed=seed, member_sampling=sampling)
            with torch.no_grad():
                runs.setdefault(sampling, []).append(env.imagine(policy, start, 20).get(("next", "observation")))
    for sampling, (a, b, c) in runs.items():
        assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(runs["trajectory"][0], runs["step"][0])
    with pytest.raises(ValueError, match="member_sampling"):
        SDEModelEnv.from_env(real, sde, member_sampling="episode")


def test_pessimistic_expectation_takes_the_worst_member():
    torch.manual_seed(0)
    real = make("sde2d")
    sde = NeuralSDEEnsemble(2, 1, members=3, hidden=16, depth=1)
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=8)
    policy = reference_controller(real)
    states = real.safety_spec.sample_state_space(256)
    expectation = GaussianExpectation()
    worst = SDEModelEnv.from_env(real, sde, batch_size=None, pessimistic=True)
    increase, _, _ = supermartingale_increase(barrier.value, worst, policy, states, expectation)
    plain = SDEModelEnv.from_env(real, sde, batch_size=None)
    for member in range(3):
        with sde.assigned(torch.full((256,), member)):
            each, _, _ = supermartingale_increase(barrier.value, plain, policy, states, expectation)
        assert bool((increase >= each - 1e-6).all())
    mixture, _, _ = supermartingale_increase(barrier.value, plain, policy, states, expectation)
    assert float(increase.mean()) > float(mixture.mean()) - 1e-6


def test_early_stopping_ends_the_fit_and_keeps_the_best_weights():
    real, rb = _data()
    torch.manual_seed(0)
    sde = NeuralSDE(2, 1, hidden=16, depth=1)
    loss = SDEModelLoss(sde, dt=real.system.dt)
    result = fit_model(loss, rb, steps=2000, batch_size=16, lr=0.05, heldout_share=0.2, patience=2, eval_every=10)
    assert result.stopped_at is not None and result.stopped_at < 2000
    every = 5
    heldout = rb[:][torch.arange(len(rb)) % every == 0]
    with torch.no_grad():
        assert float(loss.nll(heldout).mean()) == pytest.approx(min(result.heldout_nll), rel=1e-5)
    with pytest.raises(ValueError, match="heldout_share"):
        fit_model(loss, rb, steps=1, heldout_share=1.0)
    from sbrl.trainers.soft_barrier_stepper import PhaseSizes

    with pytest.raises(ValueError, match="model_heldout_share"):  # refused with the config, before any data
        PhaseSizes(model_heldout_share=1.5)


def test_ensemble_loss_scores_the_members_mean_and_checkpoints(tmp_path):
    real, rb = _data(frames=400)
    sde = NeuralSDEEnsemble(2, 1, members=3, hidden=8, depth=1)
    loss = SDEModelLoss(sde, dt=real.system.dt)
    fit_model(loss, rb, steps=5, batch_size=64)
    batch = rb[:100]
    with torch.no_grad():
        means, stds = sde.member_transition(batch["observation"], batch["action"], real.system.dt)
        by_hand = gaussian_nll(batch["next", "observation"], means, stds).sum(-1).mean(0)     # (100,)
        torch.testing.assert_close(loss.nll(batch), by_hand)
        torch.testing.assert_close(loss(batch)["loss_model_nll"], by_hand.mean())             # no bootstrap without gradients
    torch.save(sde.state_dict(), tmp_path / "m.pt")
    other = NeuralSDEEnsemble(2, 1, members=3, hidden=8, depth=1)
    other.load_state_dict(torch.load(tmp_path / "m.pt", weights_only=True))
    with torch.no_grad():
        torch.testing.assert_close(other.member_transition(batch["observation"], batch["action"], real.system.dt)[0], means)


def _disagreement_loss(weight, members=3, seed=0):
    from sbrl.modules import DeterministicPolicy
    from sbrl.objectives import SoftBarrierPolicyLoss

    torch.manual_seed(seed)
    real = make("sde2d")
    sde = NeuralSDEEnsemble(2, 1, members=members, hidden=16, depth=1) if members > 1 else NeuralSDE(2, 1, hidden=16, depth=1)
    model = SDEModelEnv.from_env(real, sde, batch_size=None, seed=0)
    policy = DeterministicPolicy.from_env(real, hidden=8)
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=8)
    loss = SoftBarrierPolicyLoss(policy, barrier, model, horizon=5, return_scale=1.0, disagreement_weight=weight)
    return real, model, policy, loss


def test_the_disagreement_penalty_is_the_discounted_spread_and_steers_the_policy_to_agreement():
    from tensordict import TensorDict

    real, model, policy, loss = _disagreement_loss(2.0)
    start = TensorDict({"observation": real.safety_spec.sample_initial(32)}, [32])
    model.set_seed(3)
    out = loss(start)
    model.set_seed(3)
    traj = model.imagine(policy, start["observation"], 5)
    means, _ = model.member_transitions(traj["observation"], traj["action"])
    expected = 2.0 * means.std(0, unbiased=False).norm(dim=-1).sum(-1).mean()
    torch.testing.assert_close(out["loss_disagreement"], expected.detach(), rtol=1e-4, atol=1e-6)
    # descending L_D alone lowers the members' spread where the policy goes
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-2)
    first = float(out["loss_disagreement"].detach())
    for _ in range(60):
        model.set_seed(3)
        optimizer.zero_grad()
        loss(start)["loss_disagreement"].backward()
        optimizer.step()
    model.set_seed(3)
    assert float(loss(start)["loss_disagreement"].detach()) < 0.7 * first
    off = _disagreement_loss(0.0)[3]
    assert float(off(start)["loss_disagreement"]) == 0.0


def test_the_disagreement_penalty_needs_an_ensemble():
    with pytest.raises(ValueError, match="disagreement_weight=1.0 needs an ensemble model"):
        _disagreement_loss(1.0, members=1)


def test_predictive_nll_is_the_members_mixture():
    """The ensemble's predictive NLL is -log of the mean of the members' step densities, computed by hand here,
    and at most the members' mean NLL; for one SDE it is the plain NLL."""
    from tensordict import TensorDict

    torch.manual_seed(0)
    sde = NeuralSDEEnsemble(2, 1, members=3, hidden=8, depth=1)
    loss = SDEModelLoss(sde, dt=0.05)
    s, a = torch.randn(16, 2), torch.randn(16, 1)
    with torch.no_grad():
        mean, std = sde.member_transition(s, a, 0.05)
    nxt = mean[0] + std[0] * torch.randn(16, 2)       # drawn from member 0's step
    td = TensorDict({"observation": s, "action": a, ("next", "observation"): nxt}, batch_size=[16])
    with torch.no_grad():
        by_hand = -torch.distributions.Normal(mean, std).log_prob(nxt).sum(-1).exp().mean(0).log()
        got, members = loss.predictive_nll(td), loss.nll(td)
    torch.testing.assert_close(got, by_hand, rtol=1e-4, atol=1e-4)
    assert bool((got <= members + 1e-5).all()) and float((members - got).mean()) > 0.01
    one = SDEModelLoss(NeuralSDE(2, 1, hidden=8, depth=1), dt=0.05)
    with torch.no_grad():
        torch.testing.assert_close(one.predictive_nll(td), one.nll(td))


def test_averaging_ends_the_fit_on_the_moving_average_of_the_iterates():
    """average_decay d: after two steps the model holds d * theta_1 + (1 - d) * theta_2, the iterates of the same fit without averaging."""
    _, rb = _data()

    def fit(steps, decay):
        torch.manual_seed(0)
        sde = NeuralSDE(2, 1, hidden=8, depth=1)
        fit_model(SDEModelLoss(sde, dt=0.1), rb, steps=steps, batch_size=32, lr=0.05, average_decay=decay)
        return dict(sde.named_parameters())

    first, second, averaged = fit(1, 0.0), fit(2, 0.0), fit(2, 0.9)
    for name, p in averaged.items():
        assert not torch.allclose(first[name], second[name])
        torch.testing.assert_close(p, 0.9 * first[name] + 0.1 * second[name])
    with pytest.raises(ValueError, match="average_decay=1.0 is invalid"):
        fit_model(SDEModelLoss(NeuralSDE(2, 1), dt=0.1), rb, steps=1, average_decay=1.0)
    from sbrl.trainers.soft_barrier_stepper import PhaseSizes

    with pytest.raises(ValueError, match="model_average_decay"):
        PhaseSizes(model_average_decay=-0.5)


def test_early_stopping_with_averaging_measures_and_keeps_the_average():
    real, rb = _data()
    torch.manual_seed(0)
    sde = NeuralSDE(2, 1, hidden=16, depth=1)
    loss = SDEModelLoss(sde, dt=real.system.dt)
    result = fit_model(loss, rb, steps=2000, batch_size=16, lr=0.05, heldout_share=0.2, patience=2, eval_every=10, average_decay=0.8)
    assert result.stopped_at is not None and result.stopped_at < 2000
    heldout = rb[:][torch.arange(len(rb)) % 5 == 0]
    with torch.no_grad():
        assert float(loss.nll(heldout).mean()) == pytest.approx(min(result.heldout_nll), rel=1e-5)
