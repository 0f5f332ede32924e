"""The soft-barrier method's pieces: known answers, composition, gradient ownership and bad inputs."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from sbrl._validation import MissingKeyError
from sbrl.trainers.barrier_phase import fit_barrier, visited_state_sampler
from sbrl.envs import Ball, Box, ControlSystem, NormReward, Point, Product, SafeControlEnv, SafetySpec, SDEModelEnv, UnitSphere, make
from sbrl.evaluation import c_martingale_bound, evaluate_policy, practical_lower_bound, summarize_rollout
from sbrl.modules import BrownianMotionWithDrift, DeterministicPolicy, GaussianExpectation, NeuralSDE, SoftBarrier, gauss_hermite, sigma_points
from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss, smooth_max
from sbrl.stats import clopper_pearson, unseen_probability


def zero_policy():
    return TensorDictModule(lambda obs: torch.zeros_like(obs), in_keys=["observation"], out_keys=["action"])


# -- known answer -----------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("d, sigma", [(0.5, 1.0), (1.0, 1.0), (0.5, 0.0)])
def test_barrier_bound_on_brownian_motion_with_drift_is_valid_and_tight(d, sigma):
    """Brownian motion with drift mu = -1 from -d enters Su = [0, inf) with probability exp(-2 d / sigma^2)."""
    mu = -1.0
    true_unsafe = math.exp(-2 * abs(mu) * d / sigma**2) if sigma > 0 else 0.0
    spec = SafetySpec(1, Point([-d]), Box([0.0], [math.inf], sample_high=[1.0]), Box([-4.0], [1.0]), NormReward((0,)))
    model = SDEModelEnv(BrownianMotionWithDrift(mu, sigma), spec, [-1.0], [1.0], dt=0.1, horizon=100, batch_size=None, seed=0)
    barrier = SoftBarrier.from_spec(spec)
    loss = BarrierLoss(barrier, model, zero_policy(), seed=0)
    generator = torch.Generator().manual_seed(0)
    fit_barrier(loss, lambda step: spec.sample_state_space(256, generator), steps=1500, lr_schedule="cosine")
    with torch.no_grad():
        lam_u = float(barrier.value(spec.sample_unsafe(4096, generator)).min())
        eta = float(barrier.value(torch.tensor([[-d]])))
    bound = eta / lam_u
    assert bound >= true_unsafe            # valid: the safe-probability bound 1 - bound is below the truth
    assert bound - true_unsafe <= 0.1      # not vacuous
    increase, _, outside = loss.increase(torch.linspace(-4.0, 0.0, 2001).unsqueeze(-1))
    assert float(increase[outside].max()) <= 1e-3


# -- the conditional expectation --------------------------------------------------------------------
def test_quadrature_is_exact_where_it_should_be():
    theta, m, s = 2.0, torch.tensor([[-0.5]]), torch.tensor([[0.3]])
    value, stderr = GaussianExpectation()(lambda x: torch.exp(theta * x), m, s)
    torch.testing.assert_close(value, torch.exp(theta * m + theta**2 * s**2 / 2), rtol=1e-5, atol=0)
    assert float(stderr.abs().max()) == 0.0
    # 6 noisy coordinates: the sigma-point rule, exact for a cubic polynomial
    expect = GaussianExpectation()
    assert expect.standard_rule(6)[0].shape == (13, 6)
    mean, std = torch.randn(4, 6, dtype=torch.float64), torch.rand(4, 6, dtype=torch.float64) + 0.1
    value, _ = expect(lambda x: (x**3 + x**2).sum(-1, keepdim=True), mean, std)
    torch.testing.assert_close(value, (mean**3 + 3 * mean * std**2 + mean**2 + std**2).sum(-1, keepdim=True))
    x, w = gauss_hermite(20)
    assert abs(float((w * x**6).sum()) - 15.0) < 1e-9
    points, weights = sigma_points(3)
    assert points.shape == (7, 3) and abs(float(weights.sum()) - 1) < 1e-12


def test_monte_carlo_reports_its_standard_error():
    expect = GaussianExpectation(rule="monte_carlo", samples=8, generator=torch.Generator().manual_seed(0))
    mean, std = torch.zeros(2000, 1), torch.ones(2000, 1)
    value, stderr = expect(lambda x: x, mean, std)
    assert abs(float(stderr.mean()) - 1 / math.sqrt(8)) < 0.03
    assert abs(float(value.std()) - 1 / math.sqrt(8)) < 0.03
    # floor-level noise on a coordinate is held at the mean
    assert GaussianExpectation().noisy_dims(torch.tensor([[1e-4, 0.2]])) == [1]


def test_smooth_max_never_exceeds_the_max():
    values = torch.rand(6400)
    soft = smooth_max(values, 50.0)
    assert float(soft) <= float(values.max()) and float(soft) > float(values.max()) - 0.05
    flat = torch.full((6400,), 0.5)  # the offset it avoids: logsumexp exceeds the max by log(N) / t
    assert float(torch.logsumexp(10 * flat, 0) / 10) == pytest.approx(0.5 + math.log(6400) / 10)
    assert float(smooth_max(flat, 10.0)) == pytest.approx(0.5)


# -- gradients move only what each loss owns --------------------------------------------------------
def _pieces():
    real = make("sde2d", seed=0)
    sde = NeuralSDE(2, 1, hidden=16, depth=1)
    model = SDEModelEnv.from_env(real, sde, batch_size=None, seed=0)
    policy = DeterministicPolicy.from_env(real, hidden=16)
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=16)
    return real, sde, model, policy, barrier


def _grads(module):
    return [p.grad for p in module.parameters() if p.grad is not None and bool(p.grad.abs().sum() > 0)]


def test_barrier_loss_moves_only_the_barrier():
    real, sde, model, policy, barrier = _pieces()
    out = BarrierLoss(barrier, model, policy, seed=0)(TensorDict({"observation": real.safety_spec.sample_state_space(64)}, [64]))
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    assert _grads(barrier) and not _grads(sde) and not _grads(policy)


def test_trajectory_eta_reduction_reaches_every_run_and_stays_below_the_max():
    """With the max over all states almost all the gradient goes to the worst run; per trajectory every run gets its share."""
    real, sde, model, policy, barrier = _pieces()
    with torch.no_grad():
        barrier.module.mlp[-1].weight.mul_(5.0)   # a steeper barrier: runs differ clearly in their largest B
        barrier.module.mlp[-1].bias.zero_()
    start = real.safety_spec.sample_initial(16, torch.Generator().manual_seed(0)).requires_grad_(True)
    share, values = {}, {}
    for reduction in ("all", "trajectory"):
        loss = SoftBarrierPolicyLoss(policy, barrier, model, horizon=10, eta_reduction=reduction, temperature=1e4, eta_penalty="log")
        model.rng.manual_seed(0)
        out = loss(TensorDict({"observation": start}, [16]))
        (grad,) = torch.autograd.grad(out["loss_eta"], start)
        norms = grad.norm(dim=-1)
        share[reduction], values[reduction] = (int((norms > 0).sum()), float(norms.max() / norms.sum())), float(out["loss_eta"].detach())
    assert share["all"][1] > 0.9 and share["trajectory"] == (16, pytest.approx(share["trajectory"][1])) and share["trajectory"][1] < 0.2
    assert values["trajectory"] <= values["all"] + 1e-6
    with pytest.raises(ValueError, match="eta_reduction"):
        SoftBarrierPolicyLoss(policy, barrier, model, eta_reduction="mean")


def test_visited_unsafe_states_join_the_unsafe_term():
    real, sde, model, policy, barrier = _pieces()
    inside = real.safety_spec.sample_unsafe(32, torch.Generator().manual_seed(1))
    fixed = {"unsafe_observation": real.safety_spec.sample_unsafe(64, torch.Generator().manual_seed(2))}
    visited = TensorDict({"observation": torch.cat((inside, real.safety_spec.sample_initial(32))), **fixed}, [64])
    terms = {}
    for flag in (False, True):
        loss = BarrierLoss(barrier, model, policy, visited_unsafe=flag, seed=0)
        with torch.no_grad():
            terms[flag] = float(loss(visited)["loss_unsafe"])
    expected = -torch.log(barrier.value(torch.cat((fixed["unsafe_observation"], inside)))).mean()
    assert terms[True] == pytest.approx(float(expected.detach()), rel=1e-5) and terms[True] != terms[False]


def test_log_initial_term_pulls_a_saturated_barrier_back_from_one():
    """B = 1 everywhere is a trivial supermartingale; only the log S0 term still has a gradient out of it."""
    real, sde, model, policy, barrier = _pieces()
    with torch.no_grad():
        barrier.module.mlp[-1].bias.fill_(12.0)   # sigmoid(12) = 0.999994
    visited = TensorDict({"observation": real.safety_spec.sample_state_space(64)}, [64])
    norms = {}
    for rule in ("linear", "log"):
        barrier.zero_grad()
        BarrierLoss(barrier, model, policy, initial_loss=rule, seed=0)(visited)["loss_initial"].backward()
        norms[rule] = float(barrier.module.mlp[-1].bias.grad.abs().sum())
    assert norms["linear"] < 1e-4 < 0.5 < norms["log"]
    with pytest.raises(ValueError, match="initial_loss"):
        BarrierLoss(barrier, model, policy, initial_loss="square")


def test_state_space_term_is_zero_inside_s_and_pulls_runs_back_into_it():
    """S = [-3, 3]^2: runs that stay inside cost nothing; a run started beyond s1 = 3 is pushed back towards S."""
    real, sde, model, policy, barrier = _pieces()
    loss = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1, state_space_weight=2.0)
    inside = torch.zeros(8, 2)
    outside = torch.tensor([[4.5, 0.0]]).expand(8, 2).clone().requires_grad_(True)
    assert float(loss(TensorDict({"observation": inside}, [8]))["loss_state_space"].detach()) == 0.0
    out = loss(TensorDict({"observation": outside}, [8]))
    # the start states (1.5 / 3 = half a half-width beyond S) and the next states both count: 2 (0.5 + (~0.5)) / 2
    assert 0.9 < float(out["loss_state_space"].detach()) < 1.1
    (grad,) = torch.autograd.grad(out["loss_state_space"], outside)
    assert bool((grad[:, 0] > 0).all())   # descending the term moves s1 back towards 3
    off = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1)
    assert float(off(TensorDict({"observation": outside.detach()}, [8]))["loss_state_space"]) == 0.0
    near_face = torch.tensor([[2.7, 0.0]]).expand(8, 2)   # inside S, within a fifth of the half-width of its face
    kept_off = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1, state_space_weight=2.0, state_space_margin=0.2)
    assert float(loss(TensorDict({"observation": near_face}, [8]))["loss_state_space"].detach()) == 0.0
    assert float(kept_off(TensorDict({"observation": near_face}, [8]))["loss_state_space"].detach()) > 0.0
    with pytest.raises(ValueError, match="state_space_weight"):
        SoftBarrierPolicyLoss(policy, barrier, model, state_space_weight=-1.0)
    with pytest.raises(ValueError, match="state_space_margin"):
        SoftBarrierPolicyLoss(policy, barrier, model, state_space_margin=1.0)


def test_subsampled_lie_term_estimates_the_full_one_without_bias():
    """``lie_states=k``: a fresh uniform draw of k states per call, whose mean over calls is the all-states term."""
    real, sde, model, policy, barrier = _pieces()
    torch.manual_seed(3)
    start = TensorDict({"observation": (torch.rand(400, 2) * 2 - 1) * 3}, [400])   # spread over S = [-3, 3]^2
    full = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1)   # horizon 1: the lie term's states are the start states
    reference = full(start)
    assert float(reference["loss_lie"].detach()) > 0
    all_of_them = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1, lie_states=400)
    assert torch.equal(all_of_them(start)["loss_lie"], reference["loss_lie"])
    sub = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1, lie_states=40)
    draws = torch.stack([sub(start)["loss_lie"].detach() for _ in range(300)])
    assert draws.std() > 0                                              # each call draws other states
    stderr = draws.std() / 300**0.5
    assert abs(float(draws.mean() - reference["loss_lie"].detach())) < 4 * float(stderr)
    out = sub(start)
    out["loss_lie"].backward()
    assert _grads(policy)                                               # the gradient still reaches the policy
    assert float(out["lie_max"].detach()) <= float(reference["lie_max"].detach())
    with pytest.raises(ValueError, match="lie_states"):
        SoftBarrierPolicyLoss(policy, barrier, model, lie_states=0)


@pytest.mark.parametrize("penalty", ["square", "log"])
def test_unsafe_edge_holds_the_policy_to_b_equal_one_on_su_where_the_barrier_reads_zero(penalty):
    """A barrier near 0 everywhere: without the edge, runs inside Su cost nothing; with it they cost >= the floor and are pushed out."""
    real, _, _, policy, barrier = _pieces()
    # the model stands still (mu = sigma = 0): the imagined states are the start states
    model = SDEModelEnv(BrownianMotionWithDrift(0.0, 0.0, state_dim=2), real.safety_spec, [-1.0], [1.0], dt=0.1, horizon=5, batch_size=None, seed=0)
    with torch.no_grad():
        barrier.module.mlp[-1].bias.fill_(-20.0)    # B ~ 2e-9 on all of S, Su included
    inside = torch.tensor([[-0.5, 1.3]]).expand(8, 2).clone().requires_grad_(True)   # Su: [-1, 0] x [1.2, 1.7]; 0.1 deep
    far = torch.tensor([[2.5, -2.5]]).expand(8, 2)
    plain = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1, eta_penalty=penalty, eta_weight=1.0)
    edged = SoftBarrierPolicyLoss(policy, barrier, model, horizon=1, eta_penalty=penalty, eta_weight=1.0, unsafe_edge=0.05)
    assert float(plain(TensorDict({"observation": inside.detach()}, [8]))["loss_eta"]) < 1e-6
    out = edged(TensorDict({"observation": inside}, [8]))
    floor = torch.sigmoid(torch.tensor(0.1 / 0.05)) ** 2 if penalty == "square" else torch.nn.functional.softplus(torch.tensor(0.1 / 0.05))
    assert float(out["loss_eta"]) >= 0.9 * float(floor)
    (grad,) = torch.autograd.grad(out["loss_eta"], inside)
    assert bool((grad[:, 1] > 0).all())           # descending the term moves s2 down, out of Su through its nearest face
    assert float(edged(TensorDict({"observation": far}, [8]))["loss_eta"]) < 1e-6   # far from Su the floor is ~0
    with pytest.raises(ValueError, match="unsafe_edge"):
        SoftBarrierPolicyLoss(policy, barrier, model, unsafe_edge=0.0)


def test_unsafe_edge_counts_a_run_up_to_its_first_state_in_su():
    """ds = dt from -0.25 into Su = [0, inf): the floor reads the entry at 0.05, not the run's later, deeper states."""
    spec = SafetySpec(1, Point([-0.25]), Box([0.0], [math.inf], sample_high=[1.0]), Box([-4.0], [1.0]), NormReward((0,)))
    model = SDEModelEnv(BrownianMotionWithDrift(1.0, 0.0), spec, [-1.0], [1.0], dt=0.1, horizon=10, batch_size=None, seed=0)
    barrier = SoftBarrier.from_spec(spec, hidden=8)
    with torch.no_grad():
        barrier.module.mlp[-1].bias.fill_(-20.0)
    loss = SoftBarrierPolicyLoss(zero_policy(), barrier, model, eta_penalty="log", eta_weight=1.0, unsafe_edge=0.05)
    out = loss(TensorDict({"observation": torch.tensor([[-0.25]])}, [1]))
    entry = float(torch.nn.functional.softplus(torch.tensor(0.05 / 0.05)))   # the run ends 0.75 deep: softplus(15) = 15
    assert abs(float(out["loss_eta"]) - entry) < 1e-3


def test_policy_loss_moves_only_the_policy_and_restores_flags():
    real, sde, model, policy, barrier = _pieces()
    sde.drift_skip.weight.requires_grad_(False)   # a user's own freeze must survive the loss
    loss = SoftBarrierPolicyLoss(policy, barrier, model, horizon=10)
    out = loss(TensorDict({"observation": real.safety_spec.sample_initial(32)}, [32]))
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    assert _grads(policy) and not _grads(sde) and not _grads(barrier)
    assert not sde.drift_skip.weight.requires_grad and sde.drift_skip.bias.requires_grad
    assert all(p.requires_grad for p in barrier.parameters())
    assert float(out["eta_traj"]) <= 1 and torch.isfinite(loss.return_scale)


def test_lie_weight_follows_violations_and_is_checkpointed():
    real, sde, model, policy, barrier = _pieces()
    loss = BarrierLoss(barrier, model, policy, lie_weight=1.0, lie_weight_growth=2.0, lie_tolerance=1e-9, seed=0)
    td = TensorDict({"observation": real.safety_spec.sample_state_space(256)}, [256])
    out = loss(td)
    assert float(out["lie_max"]) > loss.lie_tolerance and float(loss.lie_weight) == 2.0
    with torch.no_grad():
        loss(td)  # evaluation calls leave the schedule alone
    assert float(loss.lie_weight) == 2.0
    assert float(loss.state_dict()["lie_weight"]) == 2.0
    fresh = BarrierLoss(SoftBarrier.from_spec(real.safety_spec, hidden=16), model, policy)
    fresh.load_state_dict(loss.state_dict())
    assert float(fresh.lie_weight) == 2.0
    loss.set_keys(observation="visited")
    assert loss.in_keys[0] == "visited" and "loss_lie" in loss.out_keys and "BarrierLoss" in repr(loss)


# -- composition: a system of our own, written from the README ---------------------------------------
@pytest.mark.slow
def test_composition_on_a_system_defined_here():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from sbrl.envs import ControlSystem, SafeControlEnv
    from sbrl.evaluation import practical_lower_bound
    from sbrl.trainers.model_phase import collect_transitions, fit_model
    from sbrl.objectives import SDEModelLoss

    class Creep(ControlSystem):
        """ds = (0.5 + u) dt + 0.1 dW from x near -1; Su: x >= 0; reward -|x - 0.2| pulls towards Su."""

        def __init__(self):
            spec = SafetySpec(1, Box([-1.1], [-0.9]), Box([0.0], [math.inf], sample_high=[1.0]), Box([-3.0], [1.0]),
                              reward=lambda s, a: -(s[..., 0] - 0.2).abs())
            super().__init__(1, [-1.0], [1.0], dt=0.1, substeps=1, horizon=40, noise_std=[0.1],
                             noise_per_substep=False, safety_spec=spec, state_names=("x",))

        def dynamics(self, state, action):
            return 0.5 + action

    torch.manual_seed(0)
    env = SafeControlEnv(Creep(), batch_size=64, seed=0)
    policy = DeterministicPolicy.from_env(env, hidden=32)
    with torch.no_grad():
        policy.module.mlp[-1].bias.fill_(0.0)
    before = evaluate_policy(env, policy, episodes=200, seed=1)

    sde = NeuralSDE(1, 1, hidden=32, depth=2)
    model_loss = SDEModelLoss(sde, dt=env.system.dt)
    model = SDEModelEnv.from_env(env, sde, batch_size=None, seed=0)
    barrier = SoftBarrier.from_spec(env.safety_spec, hidden=32, depth=2)
    barrier_loss = BarrierLoss(barrier, model, policy, seed=0)
    policy_loss = SoftBarrierPolicyLoss(policy, barrier, model, eta_weight=5.0)
    buffer = ReplayBuffer(storage=LazyTensorStorage(20_000))
    opt_model = torch.optim.Adam(sde.parameters(), lr=1e-3)
    opt_barrier = torch.optim.Adam(barrier.parameters(), lr=1e-3)
    opt_policy = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(3):
        buffer.extend(collect_transitions(env, frames=2560))
        fit_model(model_loss, buffer, steps=300, optimizer=opt_model)
        fit_barrier(barrier_loss, visited_state_sampler(model, policy, 512), steps=150, optimizer=opt_barrier)
        for _ in range(60):
            start = env.safety_spec.sample_initial(64)
            out = policy_loss(TensorDict({"observation": start}, [64]))
            opt_policy.zero_grad()
            sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
            opt_policy.step()

    after = evaluate_policy(env, policy, episodes=200, seed=1)
    assert before.safe_rate < 0.5 and after.safe_rate > before.safe_rate + 0.4
    bound = practical_lower_bound(env, model, policy, barrier, steps=300, safe_rate=after.safe_rate, seed=0)
    assert bound.valid["practical"] and bound.valid["c_martingale"]
    assert 0 < bound.lam_u <= 1 and len(bound.delta) == 1


# -- evaluation hook on a stock TorchRL Trainer --------------------------------------------------------
def test_safety_evaluation_hook_on_a_stock_trainer(tmp_path):
    from torchrl.collectors import Collector
    from torchrl.record.loggers.csv import CSVLogger
    from torchrl.trainers import Trainer

    from sbrl.evaluation import SafetyEvaluationHook

    real, sde, model, policy, barrier = _pieces()
    env = make("sde2d", batch_size=8, seed=0)
    collector = Collector(env, policy, frames_per_batch=80, total_frames=240)
    loss = SoftBarrierPolicyLoss(policy, barrier, model, horizon=5)
    logger = CSVLogger(exp_name="hook", log_dir=str(tmp_path))
    trainer = Trainer(
        collector=collector, total_frames=240, frame_skip=1, optim_steps_per_batch=1, loss_module=loss,
        optimizer=torch.optim.Adam(policy.parameters(), lr=1e-3), logger=logger, log_interval=1, progress_bar=False,
    )
    hook = SafetyEvaluationHook(env, policy, interval=2, episodes=50, seed=0)
    hook.register(trainer)
    trainer.train()
    assert hook.count == 3 and hook.last is not None and 0 <= hook.last.safe_rate <= 1
    logged = list(tmp_path.rglob("eval_safe_rate*")) + list(tmp_path.rglob("*safe_rate*"))
    assert logged, f"nothing logged under {tmp_path}: {list(tmp_path.rglob('*'))}"
    assert hook.state_dict()["count"] == 3 and [h["iteration"] for h in hook.state_dict()["history"]] == [0, 2]  # interval 2


# -- statistics, sets and bounds ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "k, n, low, high",
    [(0, 10, 0.0, 1 - 0.025 ** (1 / 10)), (10, 10, 0.025 ** (1 / 10), 1.0), (500, 500, 0.025 ** (1 / 500), 1.0),
     (5, 10, 0.187086, 0.812914), (3, 20, 0.032071, 0.378927)],
)
def test_clopper_pearson_known_values(k, n, low, high):
    got = clopper_pearson(k, n)
    assert got[0] == pytest.approx(low, abs=2e-6) and got[1] == pytest.approx(high, abs=2e-6)


def test_c_martingale_bound():
    assert c_martingale_bound(0.0, 0.0, 100, 1.0) == 1.0
    assert c_martingale_bound(0.1, 0.001, 100, 0.5) == pytest.approx(1 - 0.2 / 0.5)
    assert c_martingale_bound(0.9, 0.1, 100, 0.9) == 0.0
    assert c_martingale_bound(0.1, 0.001, 100, 0.5, unseen=0.015) == pytest.approx(1 - 0.2 / 0.5 - 0.015)
    # zero events in n draws: the one-sided Clopper-Pearson limit, about 3 / n at 95%
    assert unseen_probability(200) == pytest.approx(clopper_pearson(0, 200, confidence=0.90)[1])
    assert unseen_probability(200) == pytest.approx(3 / 200, rel=0.01)
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="draws="):
            unseen_probability(bad)
    with pytest.raises(ValueError, match="confidence=1.0"):
        unseen_probability(200, confidence=1.0)


UNSAFE_SETS = {
    "box": (Box([-1.0, 1.2], [0.0, 1.7]), 2),
    "half_line": (Product([Box([-math.inf], [-0.75], dims=(0,), sample_low=[-3.0])], state_dim=4), 4),
    "cylinder": (Product([Ball([5.0, 0.0], 1.0, dims=(0, 1)), Box([-2.0], [5.0], dims=(2,))], state_dim=13), 13),
    "point_sphere": (Product([Point([0.5], dims=(0,)), UnitSphere(dims=(1, 2))], state_dim=3), 3),
}


@pytest.mark.parametrize("name", list(UNSAFE_SETS))
def test_dilated_set_contains_the_minkowski_sum_and_stays_lipschitz(name):
    unsafe, d = UNSAFE_SETS[name]
    g = torch.Generator().manual_seed(0)
    delta = torch.rand(d, generator=g) * 0.5
    big = unsafe.dilate(delta)
    fill = torch.randn(4000, d, generator=g) * 3
    inside = unsafe.sample(4000, g, fill=fill) if isinstance(unsafe, Product) else unsafe.sample(4000, g)
    assert bool(unsafe.contains(inside).all())
    pushed = inside + (2 * torch.rand(inside.shape, generator=g) - 1) * delta
    assert bool(big.contains(pushed).all())
    assert bool((big.margin(inside) >= unsafe.margin(inside) - 1e-6).all())
    x, y = torch.randn(4000, d, generator=g) * 4, torch.randn(4000, d, generator=g) * 4
    assert bool(((big.margin(x) - big.margin(y)).abs() <= (x - y).norm(dim=-1) + 1e-5).all())


def test_dilated_spec_and_model_env_share_s0_and_the_sde():
    real, sde, model, policy, barrier = _pieces()
    enlarged = model.with_safety_spec(real.safety_spec.dilated([0.1, 0.1]), seed=1)
    assert enlarged.sde is sde and enlarged.safety_spec.initial_set is real.safety_spec.initial_set
    assert bool(enlarged.safety_spec.is_unsafe(torch.tensor([[0.05, 1.75]])).all())
    assert not bool(real.safety_spec.is_unsafe(torch.tensor([[0.05, 1.75]])).any())


def test_barrier_outside_the_box_takes_its_value_at_the_nearest_point_of_the_box():
    barrier = SoftBarrier.from_spec(make("sde2d").safety_spec, hidden=16)   # S = [-3, 3]^2
    outside = torch.tensor([[10.0, 0.5], [-50.0, -4.0], [1e6, 1e6]])
    nearest = torch.tensor([[3.0, 0.5], [-3.0, -3.0], [3.0, 3.0]])
    assert torch.equal(barrier.value(outside), barrier.value(nearest))
    assert torch.isfinite(barrier.logit(torch.full((1, 2), 1e30))).all()


# -- bad inputs -----------------------------------------------------------------------------------------
def test_bad_inputs_give_clear_errors():
    real, sde, model, policy, barrier = _pieces()
    loss = BarrierLoss(barrier, model, policy)
    with pytest.raises(MissingKeyError, match="BarrierLoss needs the key 'observation'"):
        loss(TensorDict({"obs": torch.zeros(4, 2)}, [4]))
    with pytest.raises(ValueError, match="input 'observation' holds 1 non-finite"):
        loss(TensorDict({"observation": torch.tensor([[0.0, float("nan")], [0.0, 0.0]])}, [2]))
    with pytest.raises(ValueError, match="last dimension must be 2"):
        loss(TensorDict({"observation": torch.zeros(4, 3)}, [4]))
    with pytest.raises(ValueError, match="samples=0 is invalid"):
        GaussianExpectation(rule="monte_carlo", samples=0)
    with pytest.raises(ValueError, match="rule='sobol' is not supported"):
        GaussianExpectation(rule="sobol")
    with pytest.raises(ValueError, match="lie_weight=-1.0 is invalid"):
        BarrierLoss(barrier, model, policy, lie_weight=-1.0)
    with pytest.raises(ValueError, match="eta_weight=nan is invalid"):
        SoftBarrierPolicyLoss(policy, barrier, model, eta_weight=float("nan"))
    with pytest.raises(ValueError, match="gamma=1.5 is invalid"):
        SoftBarrierPolicyLoss(policy, barrier, model, gamma=1.5)
    with pytest.raises(TypeError, match="barrier must be a sbrl.modules.SoftBarrier"):
        BarrierLoss(nn.Linear(2, 1), model, policy)
    with pytest.raises(TypeError, match="NeuralSDE interface"):
        SDEModelEnv.from_env(real, nn.Linear(2, 2))
    with pytest.raises(ValueError, match="delta=.* is invalid"):
        real.safety_spec.dilated([-0.1, 0.0])
    with pytest.raises(ValueError, match="episodes=0 is invalid"):
        evaluate_policy(real, policy, episodes=0)
    with pytest.raises(TypeError, match="env must be a SafeControlEnv"):
        evaluate_policy(model, policy, episodes=10)
    with pytest.raises(ValueError, match=r"expected a rollout of shape \(episodes, T\)"):
        summarize_rollout(TensorDict({"observation": torch.zeros(4, 2)}, [4]))


# -- the evaluator's definitions, pinned ----------------------------------------------------------
def test_delta_is_measured_on_noise_free_pairs():
    """With the true sde2d dynamics and the real env's substeps as the model, noise-free pairs agree exactly;
    pairs with independent noise would differ by the noise (tenths), so a Delta measured that way fails here."""
    from sbrl.control import reference_controller
    from sbrl.evaluation import model_mismatch

    from sbrl.envs import SystemDynamics

    real = make("sde2d")
    model = SDEModelEnv.from_env(real, SystemDynamics(real.system), batch_size=None, seed=0, substeps=real.system.substeps)
    policy = reference_controller(real)
    delta = model_mismatch(real, model, policy, episodes=50, seed=0)
    assert float(delta.max()) < 1e-4, delta


@pytest.mark.parametrize("name", ["sde2d", "cartpole", "rocket", "quadrotor"])
def test_the_known_model_is_the_real_system_step_for_step(name):
    """Its own integrator, substeps and projection: the same noise-free trajectories (Delta 0), unlike a drift-only adapter on the rigid bodies."""
    from sbrl.control import reference_controller
    from sbrl.envs import KnownModelEnv
    from sbrl.evaluation import model_mismatch

    real = make(name)
    delta = model_mismatch(real, KnownModelEnv.from_env(real, batch_size=None, seed=0), reference_controller(real), episodes=20, seed=0)
    assert float(delta.max()) < 1e-4, delta
    known = KnownModelEnv.from_env(real, batch_size=None, seed=0)
    state = real.safety_spec.sample_initial(5)
    action = real.system.clip_action(torch.randn(5, real.system.action_dim))
    mean, std = known.transition(state, action)
    torch.testing.assert_close(mean, real.system.step(state, action, noise=False))
    torch.testing.assert_close(std, real.system.step_noise_std.expand(5, -1))


def test_ville_is_null_where_the_supermartingale_condition_fails_and_vacuous_bounds_are_flagged():
    """Drift +1 towards Su from -0.5: B cannot be a supermartingale there, so Ville's number is withheld."""
    spec = SafetySpec(1, Point([-0.5]), Box([0.0], [math.inf], sample_high=[1.0]), Box([-4.0], [1.0]), NormReward((0,)))
    model = SDEModelEnv(BrownianMotionWithDrift(1.0, 0.5), spec, [-1.0], [1.0], dt=0.1, horizon=40, batch_size=None, seed=0)
    real = SafeControlEnv(_ConstantDriftSystem(spec, 1.0, 0.5), seed=0)
    bound = practical_lower_bound(real, model, zero_policy(), SoftBarrier.from_spec(spec, hidden=16, depth=1), steps=50,
                                  episodes=20, batch_size=128, seed=0, safe_rate=0.0)
    assert bound.c * bound.horizon > 1e-3
    assert bound.ville is None and "not a supermartingale" in bound.conditions["ville"]
    assert "ville" not in bound.valid and bound.headline == "c_martingale" and set(bound.assumptions) == {"practical", "ville", "c_martingale"}
    assert bound.vacuous["practical"] is not None and bound.practical == 0.0


class _ConstantDriftSystem(ControlSystem):
    """The BrownianMotionWithDrift dynamics as a real system (for the evaluator's noise-free Delta)."""

    def __init__(self, spec, mu, sigma):
        super().__init__(1, [-1.0], [1.0], dt=0.1, substeps=1, horizon=40, noise_std=[sigma], noise_per_substep=False,
                         safety_spec=spec, state_names=("x",))
        self.mu = mu

    def dynamics(self, state, action):
        return torch.full_like(state, self.mu)


def test_fit_barrier_anneals_its_rate_and_gives_it_back():
    real = make("sde2d")
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=None, seed=0)
    policy = DeterministicPolicy.from_env(real, hidden=8)
    loss = BarrierLoss(SoftBarrier.from_spec(real.safety_spec, hidden=8, depth=1), model, policy, seed=0)
    optimizer = torch.optim.Adam(loss.barrier.parameters(), lr=1e-2)
    seen = []

    def sample(step):
        seen.append(optimizer.param_groups[0]["lr"])
        return real.safety_spec.sample_state_space(32)

    fit_barrier(loss, sample, steps=50, optimizer=optimizer, lr_schedule="cosine", final_lr_share=0.01)
    assert seen[0] == pytest.approx(1e-2) and seen[-1] < 2e-4 and all(a >= b for a, b in zip(seen, seen[1:]))
    assert optimizer.param_groups[0]["lr"] == 1e-2 and "initial_lr" not in optimizer.param_groups[0]
    seen.clear()
    fit_barrier(loss, sample, steps=5, optimizer=optimizer)
    assert seen == [1e-2] * 5
    # an optimizer under a scheduler of its own: annealed from its current rate, its initial_lr kept
    torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.5).step()
    seen.clear()
    fit_barrier(loss, sample, steps=10, optimizer=optimizer, lr_schedule="cosine")
    assert seen[0] == pytest.approx(5e-3) and optimizer.param_groups[0]["lr"] == pytest.approx(5e-3)
    assert optimizer.param_groups[0]["initial_lr"] == 1e-2
    with pytest.raises(ValueError, match="lr_schedule='step' is unknown"):
        fit_barrier(loss, sample, steps=5, lr_schedule="step")


def test_visited_term_pulls_a_saturated_barrier_down_where_the_lie_term_cannot():
    """Along visited states where B has saturated at 1, the lie term has no gradient (1 -> 1 is no increase); -log(1 - B) has."""
    real, sde, model, policy, barrier = _pieces()
    with torch.no_grad():
        barrier.module.mlp[-1].bias.fill_(12.0)   # sigmoid(12) = 0.999994
    states = real.safety_spec.sample_state_space(64, torch.Generator().manual_seed(3))
    visited = TensorDict({"observation": states[~real.safety_spec.is_unsafe(states)]}, [])
    grads = {}
    for term, weight in (("loss_lie", 0.0), ("loss_visited", 0.1)):
        barrier.zero_grad()
        out = BarrierLoss(barrier, model, policy, visited_weight=weight, seed=0)(visited)
        out[term].backward()
        grads[term] = float(barrier.module.mlp[-1].bias.grad)
    assert abs(grads["loss_lie"]) < 1e-4 and grads["loss_visited"] == pytest.approx(0.1, rel=1e-3)
    assert float(BarrierLoss(barrier, model, policy, seed=0)(visited)["loss_visited"]) == 0.0  # off by default
    with pytest.raises(ValueError, match="visited_weight"):
        BarrierLoss(barrier, model, policy, visited_weight=-1.0)
