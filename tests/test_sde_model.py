"""The neural SDE, its TorchRL model env and its likelihood loss."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import check_env_specs

from sbrl.envs import Box, ControlSystem, NormReward, SafeControlEnv, SafetySpec, SDEModelEnv, make
from sbrl.trainers import TrainingDivergedError, collect_transitions, fit_model
from sbrl.modules import NeuralSDE
from sbrl.objectives import SDEModelLoss
from sbrl.stats import gaussian_nll


# -- a known linear SDE, written as a user would write their own system --------------------------
class LinearSDE(ControlSystem):
    """ds = (A s + B a) dt + sigma dW, one Euler-Maruyama step per control step (exact Gaussian)."""

    A = torch.tensor([[0.0, 1.0], [-1.0, -0.5]])
    B = torch.tensor([[0.0], [1.0]])

    def __init__(self, sigma=(0.1, 0.2), dt=0.1):
        spec = SafetySpec(
            state_dim=2,
            initial_set=Box([-0.1, -0.1], [0.1, 0.1]),
            unsafe_set=Box([2.0, 2.0], [3.0, 3.0]),
            state_space=Box([-3.0, -3.0], [3.0, 3.0]),
            reward=NormReward(dims=(0, 1)),
        )
        super().__init__(2, [-2.0], [2.0], dt, 1, 50, sigma, True, spec, ("p", "v"))

    def dynamics(self, state, action):
        return state @ self.A.T + action @ self.B.T


def one_step_data(system, n, generator):
    s = system.safety_spec.sample_state_space(n, generator)
    low, high = system.action_low, system.action_high
    a = low + (high - low) * torch.rand(n, system.action_dim, generator=generator)
    s2 = system.step(s, a, generator=generator)
    return TensorDict({"observation": s, "action": a, ("next", "observation"): s2}, batch_size=[n])


def buffer_of(data):
    rb = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
    rb.extend(data)
    return rb


def fit(sde, data, dt, steps, lr=3e-3, batch=512):
    """Adam with a cosine decay to lr/100 over the run."""
    optimizer = torch.optim.Adam(sde.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps, eta_min=lr * 0.01)
    loss = SDEModelLoss(sde, dt)
    return fit_model(loss, buffer_of(data), steps=steps, batch_size=batch, optimizer=optimizer, scheduler=schedule).nll


@pytest.mark.slow
def test_recovers_a_known_linear_sde():
    system = LinearSDE()
    g = torch.Generator().manual_seed(0)
    train, test = one_step_data(system, 6000, g), one_step_data(system, 2000, g)
    sde = NeuralSDE(2, 1, hidden=64, depth=2)
    fit(sde, train, system.dt, steps=3000)
    s, a = test["observation"], test["action"]
    with torch.no_grad():
        true_drift = system.dynamics(s, a)
        rel = (sde.drift(s, a) - true_drift).norm() / true_drift.norm()
        g_hat = sde.diffusion(s).mean(0)
    assert rel < 0.10, f"drift relative error {rel:.3f}"
    torch.testing.assert_close(g_hat, system.noise_std, rtol=0.10, atol=0.0)


# (system, episodes, episode length, NLL margin on the noisy coordinates in nats per coordinate)
BENCHMARK_FITS = [
    ("sde2d", 40, 100, 0.1),
    ("cartpole", 400, 10, 0.3),
    ("rocket", 400, 10, 0.6),
    ("quadrotor", 50, 80, 0.3),
]


def random_policy_transitions(name, episodes, length, seed):
    """Transitions of uniformly random actions from S0, gathered by a TorchRL collector."""
    env = make(name, batch_size=episodes, seed=seed, horizon=length)
    torch.manual_seed(seed)
    return env.system, collect_transitions(env, episodes * length)


@pytest.mark.slow
@pytest.mark.parametrize("name, episodes, length, margin", BENCHMARK_FITS)
def test_fits_benchmark_systems_near_the_true_density(name, episodes, length, margin):
    system, train = random_policy_transitions(name, episodes, length, seed=0)
    _, test = random_policy_transitions(name, episodes, length, seed=1)
    assert 3000 <= train.shape[0] <= 5000
    sde = NeuralSDE(system.state_dim, system.action_dim)
    history = fit(sde, train, system.dt, steps=2500)
    assert history[-1] < history[0]
    s, a, s2 = test["observation"], system.clip_action(test["action"]), test["next", "observation"]
    noisy = list(system.noisy_dims)
    with torch.no_grad():
        model_nll = gaussian_nll(s2, *sde.transition(s, a, system.dt))[:, noisy].mean(0)
        true_nll = system.transition_nll(s, a, s2).mean(0)
        g_hat = sde.diffusion(s).mean(0)
    gap = model_nll - true_nll
    print(f"{name}: NLL gap {gap.tolist()}, g {g_hat.tolist()}")
    assert (gap < margin).all(), f"{name}: NLL gap per noisy coordinate {gap.tolist()} >= {margin}"
    torch.testing.assert_close(g_hat[noisy], system.noise_std[noisy], rtol=0.15, atol=0.0)
    quiet = [i for i in range(system.state_dim) if i not in noisy]
    # noise-free coordinates: almost none of their motion is attributed to noise (a coordinate that
    # never moves, like the rocket's roll rate, sits at the floor)
    bound = torch.clamp(0.05 * sde.diffusion_scale[quiet], min=2 * sde.diffusion_floor)
    assert (g_hat[quiet] < bound).all(), (g_hat[quiet], bound)


# -- rollouts and gradients ----------------------------------------------------------------------
def squashed_policy(env, hidden=16):
    low, high = env.action_low, env.action_high
    net = nn.Sequential(nn.Linear(env.sde.state_dim, hidden), nn.Tanh(), nn.Linear(hidden, env.sde.action_dim), nn.Tanh())

    def act(observation):
        return low + (high - low) * 0.5 * (net(observation) + 1)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"]), net


def small_model_env(name="rocket", batch=8, **kwargs):
    real = make(name, batch_size=batch, seed=0)
    sde = NeuralSDE(real.system.state_dim, real.system.action_dim, hidden=32, depth=2)
    return real, SDEModelEnv.from_env(real, sde, seed=3, **kwargs)


def objective(td):
    return td["next", "reward"].sum() - td["next", "unsafe_margin"].square().sum()


@pytest.mark.parametrize("substeps", [1, 3])
def test_rollout_gradients_equal_a_hand_written_loop(substeps):
    real, model = small_model_env(substeps=substeps)
    policy, net = squashed_policy(model)
    s0 = real.reset()["observation"]
    td = model.rollout(12, policy, tensordict=model.reset(TensorDict(observation=s0, batch_size=[8])), auto_reset=False)
    grads = torch.autograd.grad(objective(td), list(net.parameters()) + list(model.sde.parameters()))

    # the same networks and the same noise, by hand: one draw of (substeps, batch, d) per step
    sde, spec, g = model.sde, model.safety_spec, torch.Generator().manual_seed(3)
    s, total, h = s0, 0.0, model.dt / substeps
    for _ in range(12):
        a = policy(TensorDict(observation=s, batch_size=[8]))["action"]
        z = torch.randn(substeps, *s.shape, generator=g)
        s_next = s
        for k in range(substeps):
            s_next = s_next + sde.drift(s_next, a) * h + sde.diffusion(s_next) * z[k] * math.sqrt(h)
        total = total + spec.reward(s, a).sum() - spec.unsafe_margin(s_next).square().sum()
        s = s_next
    hand = torch.autograd.grad(total, list(net.parameters()) + list(model.sde.parameters()))
    assert all(x.abs().sum() > 0 for x in grads[: len(list(net.parameters()))])
    for x, y in zip(grads, hand):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("solver", ["euler", "milstein"])
def test_fused_imagine_equals_env_rollout(solver):
    real, model = small_model_env(substeps=2, solver=solver)
    policy, net = squashed_policy(model)
    s0 = real.reset()["observation"]
    model.set_seed(9)
    td = model.rollout(15, policy, tensordict=model.reset(TensorDict(observation=s0, batch_size=[8])), auto_reset=False)
    g1 = torch.autograd.grad(objective(td), list(net.parameters()))
    model.set_seed(9)
    fused = model.imagine(policy, s0, horizon=15)
    g2 = torch.autograd.grad(objective(fused), list(net.parameters()))
    for key in ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "cost"), ("next", "unsafe_margin")]:
        torch.testing.assert_close(fused[key], td[key], rtol=1e-5, atol=1e-5)
    for x, y in zip(g1, g2):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)


def test_frozen_model_gets_no_gradient_but_policy_does():
    real, model = small_model_env()
    policy, net = squashed_policy(model)
    model.sde.requires_grad_(False)
    td = model.imagine(policy, real.reset()["observation"], horizon=5)
    objective(td).backward()
    assert all(p.grad is None for p in model.sde.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_model_env_never_done_and_runs_full_length():
    real, model = small_model_env("sde2d", batch=6)
    td = model.rollout(150, tensordict=model.reset(), auto_reset=False)
    assert td.shape == (6, 150) and not td["next", "done"].any()
    assert model.safety_spec.in_initial(td["observation"][:, 0]).all()


def test_unbatched_model_env_takes_any_batch_of_start_states():
    real = make("sde2d", batch_size=4, seed=0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), seed=0, batch_size=None)
    start = TensorDict(observation=torch.zeros(3, 7, 2), batch_size=[3, 7])
    assert model.rollout(5, tensordict=model.reset(start), auto_reset=False).shape == (3, 7, 5)
    fused = model.imagine(lambda td: td.set("action", torch.zeros(*td.batch_size, 1)), torch.zeros(16, 2), 4)
    assert fused.shape == (16, 4) and fused["next", "observation"].shape == (16, 4, 2)


def test_model_env_seed_reproduces_and_noise_off_is_deterministic():
    real, model = small_model_env()
    policy, _ = squashed_policy(model)
    s0 = real.reset()["observation"]
    runs = []
    for seed in (4, 4, 5):
        model.set_seed(seed)
        runs.append(model.imagine(policy, s0, 10)["next", "observation"])
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], runs[2])
    quiet = SDEModelEnv.from_env(real, model.sde, process_noise=False)
    assert torch.equal(quiet.imagine(policy, s0, 10)["next", "observation"], quiet.imagine(policy, s0, 10)["next", "observation"])


def test_fit_model_fits_normalization_once_by_default():
    system = LinearSDE()
    rb = buffer_of(one_step_data(system, 512, torch.Generator().manual_seed(0)))
    sde = NeuralSDE(2, 1, hidden=8, depth=1)
    loss = SDEModelLoss(sde, dt=system.dt)
    assert not sde.normalization_fitted
    fit_model(loss, rb, steps=1)
    assert sde.normalization_fitted and "normalization_fitted" in sde.state_dict()
    scale = sde.state_norm.scale.clone()
    rb.extend(one_step_data(system, 512, torch.Generator().manual_seed(1)).apply(lambda x: 3 * x))
    fit_model(loss, rb, steps=1)
    assert torch.equal(sde.state_norm.scale, scale)
    fit_model(loss, rb, steps=1, refit_normalization=True)
    assert not torch.equal(sde.state_norm.scale, scale)


def test_deterministic_mode_has_zero_diffusion_and_finite_loss():
    sde = NeuralSDE(2, 1, hidden=8, depth=1, deterministic=True)
    assert sde.diffusion(torch.randn(4, 2)).abs().max() == 0
    data = TensorDict({"observation": torch.randn(8, 2), "action": torch.randn(8, 1), ("next", "observation"): torch.randn(8, 2)}, [8])
    assert torch.isfinite(SDEModelLoss(sde, dt=0.1)(data)["loss_model_nll"])


def test_input_clip_bounds_the_coefficients_far_from_the_data():
    clipped, free = NeuralSDE(2, 1, hidden=8, depth=1), NeuralSDE(2, 1, hidden=8, depth=1, input_clip=None)
    free.load_state_dict(clipped.state_dict())
    states, actions = torch.randn(256, 2), torch.randn(256, 1)
    following = states + 0.1 * torch.randn(256, 2)
    for sde in (clipped, free):
        sde.fit_normalization(states, actions, following, dt=0.1)
    a = torch.zeros(3, 1)
    near, far, farther = torch.full((3, 2), 0.5), torch.full((3, 2), 1e3), torch.full((3, 2), 1e5)
    # inside the clip nothing changes; far outside the coefficients are those at the clip
    assert torch.allclose(clipped.drift(near, a), free.drift(near, a))
    assert torch.equal(clipped.drift(far, a), clipped.drift(farther, a))
    assert torch.equal(clipped.diffusion(far), clipped.diffusion(farther))
    assert not torch.allclose(free.drift(far, a), free.drift(farther, a))
    with pytest.raises(ValueError, match="input_clip=-1.0 is invalid"):
        NeuralSDE(2, 1, input_clip=-1.0)


@pytest.mark.parametrize("name", ["sde2d", "cartpole", "rocket", "quadrotor"])
@pytest.mark.parametrize("batch", [None, 4])
def test_check_env_specs_on_model_env(name, batch):
    real = make(name, batch_size=batch, seed=0)
    sde = NeuralSDE(real.system.state_dim, real.system.action_dim, hidden=8, depth=1)
    check_env_specs(SDEModelEnv.from_env(real, sde, seed=0))


# -- the loss ------------------------------------------------------------------------------------
def test_loss_is_the_exact_gaussian_nll_and_keys_are_configurable():
    sde = NeuralSDE(3, 2, hidden=8, depth=1)
    data = TensorDict({"obs": torch.randn(32, 3), "act": torch.randn(32, 2), ("next", "obs"): torch.randn(32, 3)}, [32])
    loss = SDEModelLoss(sde, dt=0.05)
    loss.set_keys(observation="obs", action="act", next_observation=("next", "obs"))
    out = loss(data)
    mean, std = sde.transition(data["obs"], data["act"], 0.05)
    expected = -torch.distributions.Normal(mean, std).log_prob(data["next", "obs"]).sum(-1).mean()
    torch.testing.assert_close(out["loss_model_nll"], expected)
    assert not out["model_mse"].requires_grad and not out["model_pred_std"].requires_grad
    out["loss_model_nll"].backward()
    assert all(p.grad is not None for p in sde.drift_net.parameters())


def test_beta_one_gives_the_mean_the_squared_errors_gradient_and_keeps_the_held_out_score_plain():
    torch.manual_seed(0)
    sde = NeuralSDE(3, 2, hidden=8, depth=1)
    data = TensorDict({"observation": torch.randn(32, 3), "action": torch.randn(32, 2), ("next", "observation"): torch.randn(32, 3)}, [32])
    mean, _ = sde.transition(data["observation"], data["action"], 0.05)
    mse_grads = torch.autograd.grad((0.5 * (data["next", "observation"] - mean) ** 2).sum(-1).mean(), list(sde.drift_net.parameters()))
    beta_grads = torch.autograd.grad(SDEModelLoss(sde, dt=0.05, beta=1.0)(data)["loss_model_nll"], list(sde.drift_net.parameters()))
    plain_grads = torch.autograd.grad(SDEModelLoss(sde, dt=0.05)(data)["loss_model_nll"], list(sde.drift_net.parameters()))
    for got, expected, plain in zip(beta_grads, mse_grads, plain_grads):
        torch.testing.assert_close(got, expected)                        # the predicted std cancels from the mean's gradient
        assert not torch.allclose(plain, expected)                        # where the plain NLL scales it by 1 / std^2
    torch.testing.assert_close(SDEModelLoss(sde, dt=0.05, beta=0.5).nll(data), SDEModelLoss(sde, dt=0.05).nll(data))
    with pytest.raises(ValueError, match="beta=2"):
        SDEModelLoss(sde, dt=0.05, beta=2)


# -- bad input -----------------------------------------------------------------------------------
def test_bad_inputs_name_the_key_or_shape():
    sde = NeuralSDE(2, 1, hidden=8, depth=1)
    loss = SDEModelLoss(sde, dt=0.1)
    good = TensorDict({"observation": torch.randn(4, 2), "action": torch.randn(4, 1), ("next", "observation"): torch.randn(4, 2)}, [4])
    with pytest.raises(KeyError, match=r"needs the key 'action' \(action\)"):
        loss(good.exclude("action"))
    with pytest.raises(ValueError, match="'observation' has shape \\(4, 3\\)"):
        loss(good.clone().set("observation", torch.randn(4, 3)))
    bad = good.clone()
    bad["next", "observation"][1, 0] = float("nan")
    with pytest.raises(ValueError, match="'next_observation' holds 1 non-finite"):
        loss(bad)
    with pytest.raises(ValueError, match="state holds 1 non-finite"):
        sde.fit_normalization(bad["next", "observation"], good["action"], good["observation"], 0.1)
    real, model = small_model_env("sde2d", batch=4)
    with pytest.raises(ValueError, match="observation has shape \\(4, 5\\)"):
        model.reset(TensorDict(observation=torch.zeros(4, 5), batch_size=[4]))
    with pytest.raises(ValueError, match="the SDE models 2 states but the safety spec has 13"):
        SDEModelEnv(sde, make("rocket").safety_spec, [-1.0], [1.0], 0.1, 10)
    with pytest.raises(ValueError, match="solver='srk' is not supported"):
        SDEModelEnv.from_env(real, sde, solver="srk")
    with pytest.raises(ValueError, match="hidden=0 is invalid"):
        NeuralSDE(2, 1, hidden=0)


def test_fit_model_stops_on_divergence_without_applying_the_bad_step():
    system = LinearSDE()
    data = one_step_data(system, 256, torch.Generator().manual_seed(0))
    data["next", "observation"][:] = data["next", "observation"] * 1e6  # absurd targets
    sde = NeuralSDE(2, 1, hidden=8, depth=1)
    loss = SDEModelLoss(sde, dt=system.dt)
    rb = buffer_of(data)
    fit_model(loss, rb, steps=1, refit_normalization=True)
    before = [p.detach().clone() for p in sde.parameters()]
    sde.diffusion_net[-1].bias.data.fill_(-50.0)  # g -> floor: the NLL explodes
    snapshot = [p.detach().clone() for p in sde.parameters()]
    with pytest.raises(TrainingDivergedError, match="model NLL diverged at step 0"):
        fit_model(loss, rb, steps=5, refit_normalization=False, explode_factor=0.0)
    assert all(torch.equal(p, q) for p, q in zip(sde.parameters(), snapshot))
    assert len(before) == len(snapshot)
    with pytest.raises(ValueError, match="replay buffer is empty"):
        fit_model(loss, ReplayBuffer(storage=LazyTensorStorage(10)), steps=1)


def test_state_dict_round_trip_with_weights_only_carries_normalisation(tmp_path):
    system = LinearSDE()
    data = one_step_data(system, 512, torch.Generator().manual_seed(0))
    sde = NeuralSDE(2, 1, hidden=8, depth=1)
    fit_model(SDEModelLoss(sde, dt=system.dt), buffer_of(data), steps=5)
    torch.save(sde.state_dict(), tmp_path / "model.pt")
    restored = NeuralSDE(2, 1, hidden=8, depth=1)
    restored.load_state_dict(torch.load(tmp_path / "model.pt", weights_only=True))
    s, a = data["observation"][:8], data["action"][:8]
    assert bool(restored.normalization_fitted)
    for x, y in zip(sde.transition(s, a, 0.1), restored.transition(s, a, 0.1)):
        assert torch.equal(x, y)


def test_fit_model_progress_is_throttled_when_piped(capsys):
    s = torch.randn(512, 1)
    a = torch.randn(512, 1)
    data = TensorDict({"observation": s, "action": a, ("next", "observation"): s + 0.1 * a}, [512])
    buffer = ReplayBuffer(storage=LazyTensorStorage(1000))
    buffer.extend(data)
    fit_model(SDEModelLoss(NeuralSDE(1, 1, hidden=8, depth=1), dt=0.1), buffer, steps=400, batch_size=16, progress=True)
    err = capsys.readouterr().err
    assert "model" in err and err.count("nll=") <= 20, f"{err.count('nll=')} postfix updates for 400 steps"


# -- the model in the loop: known normalisation, the data rule, the per-iteration schedule ------------
@pytest.mark.parametrize("name", ["sde2d", "cartpole", "rocket", "quadrotor"])
def test_the_known_normalisation_covers_s_whatever_the_first_data(name):
    env = make(name, batch_size=4, seed=0)
    spec, system = env.safety_spec, env.system
    sde = NeuralSDE(system.state_dim, system.action_dim, input_clip=1.0)
    far = collect_transitions(env, 4 * system.horizon)  # random actions: data far from covering S
    sde.fit_normalization(far["observation"], far["action"], far["next", "observation"], system.dt,
                          state_box=spec.state_box(), action_box=(system.action_low, system.action_high))
    low, high = spec.state_box()
    corners = torch.stack((low, high))
    torch.testing.assert_close(sde.state_norm(corners), torch.tensor([[-1.0], [1.0]]).expand(2, system.state_dim))
    inside = spec.sample_state_space(256, torch.Generator().manual_seed(0))
    assert bool((sde._state_input(inside).abs() <= 1).all()), "every state of S is seen unclamped"
    torch.testing.assert_close(sde.action_norm(torch.stack((system.action_low, system.action_high))).abs(), torch.ones(2, system.action_dim))


def test_fit_model_drops_transitions_that_leave_s():
    spec_box = Box([-1.0], [1.0])
    s = torch.cat((torch.linspace(-0.9, 0.9, 256), torch.full((256,), 50.0))).unsqueeze(-1)
    a = torch.zeros_like(s)
    data = TensorDict({"observation": s, "action": a, ("next", "observation"): s * 0.9}, [512])
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb.extend(data)
    sde = NeuralSDE(1, 1, hidden=8, depth=1)
    fit_model(SDEModelLoss(sde, dt=0.1), rb, steps=2, state_space=spec_box)
    # the velocities' normalisation saw only the transitions inside S: (0.9 s - s) / 0.1 = -s for |s| < 1
    assert float(sde.velocity_norm.mean.abs()) < 0.05 and float(sde.velocity_norm.scale) < 1.0
    outside = ReplayBuffer(storage=LazyTensorStorage(1000))
    outside.extend(data[256:])
    with pytest.raises(ValueError, match="none of the 256 real transitions stays inside"):
        fit_model(SDEModelLoss(NeuralSDE(1, 1), dt=0.1), outside, steps=2, state_space=spec_box)


def test_fit_model_draws_its_recent_share_of_every_batch_from_the_newest_transitions():
    """With recency, a fixed share of each batch comes from the buffer's newest rows (the batch just collected), the
    rest uniformly from all of them, after the data rule; the newest data, with other dynamics here, is then fitted better."""

    class Recording(SDEModelLoss):
        def forward(self, tensordict):
            self.seen.append(tensordict["observation"].detach().clone())
            return super().forward(tensordict)

    old = torch.linspace(-0.9, -0.01, 512).unsqueeze(-1)
    new = torch.linspace(0.01, 0.9, 64).unsqueeze(-1)
    outside = torch.full((32,), 50.0).unsqueeze(-1)   # newest too, but outside S: dropped first
    s = torch.cat((old, new, outside))
    nxt = torch.cat((old * 0.9, new * 0.5, outside))
    data = TensorDict({"observation": s, "action": torch.zeros_like(s), ("next", "observation"): nxt}, [s.shape[0]])
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb.extend(data)

    def fit(share):
        torch.manual_seed(0)
        loss = Recording(NeuralSDE(1, 1, hidden=16, depth=1), dt=0.1)
        loss.seen = []
        fit_model(loss, rb, steps=300, batch_size=64, state_space=Box([-1.0], [1.0]), recent=96, recent_share=share)
        drawn = torch.cat(loss.seen)
        newest_rows = TensorDict({"observation": new, "action": torch.zeros_like(new), ("next", "observation"): new * 0.5}, [64])
        with torch.no_grad():
            return float((drawn > 0).float().mean()), float(loss.nll(newest_rows).mean()), float(drawn.max())

    share_uniform, nll_uniform, top = fit(0.0)
    share_recent, nll_recent, _ = fit(0.5)
    assert top < 1.0                                                   # the rows outside S are never drawn
    assert share_uniform == pytest.approx(64 / 576, abs=0.02)
    assert share_recent == pytest.approx(0.5 + 0.5 * 64 / 576, abs=0.02)
    assert nll_recent < nll_uniform
    with pytest.raises(ValueError, match="recent_share=1.0 is invalid"):
        fit_model(SDEModelLoss(NeuralSDE(1, 1), dt=0.1), rb, steps=1, recent=8, recent_share=1.0)
    from sbrl.trainers import PhaseSizes
    with pytest.raises(ValueError, match="model_recent_share"):
        PhaseSizes(model_recent_share=-0.1)


def test_the_model_learning_rate_restarts_every_iteration():
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    def lr_after_two_iterations(restart: bool) -> list[float]:
        real = make("sde2d", batch_size=8, seed=0)
        model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
        policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
        rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
        rb.extend(collect_transitions(real, 800))
        sizes = PhaseSizes(model_steps=20, model_lr_decay=0.9, model_lr_restart=restart, barrier_steps=2, policy_steps=1,
                           policy_batch_size=4, imagined_episodes=4)
        stepper = SoftBarrierStepper(SDEModelLoss(model.sde, dt=model.dt), BarrierLoss(barrier, model, policy),
                                     SoftBarrierPolicyLoss(policy, barrier, model, horizon=5), rb, sizes, seed=0)
        lrs = []
        for _ in range(2):
            stepper.step(None, None)
            lrs.append(stepper.model_optimizer.param_groups[0]["lr"])
        return lrs

    restarted, decayed = lr_after_two_iterations(True), lr_after_two_iterations(False)
    assert restarted[0] == pytest.approx(1e-3 * 0.9**20) and restarted[1] == pytest.approx(restarted[0])
    assert decayed[1] == pytest.approx(1e-3 * 0.9**40)


def test_the_clamp_box_makes_the_model_outside_s_its_value_at_the_edge():
    sde = NeuralSDE(2, 1, hidden=8, depth=1)
    s = torch.randn(64, 2)
    sde.fit_normalization(s, torch.randn(64, 1), s + 0.1, 0.1, clamp_box=([-1.0, -2.0], [1.0, 2.0]))
    a = torch.zeros(2, 1)
    far, edge = torch.tensor([[50.0, -9.0], [0.5, 7.0]]), torch.tensor([[1.0, -2.0], [0.5, 2.0]])
    with torch.no_grad():
        torch.testing.assert_close(sde.drift(far, a), sde.drift(edge, a))
        torch.testing.assert_close(sde.diffusion(far), sde.diffusion(edge))


@pytest.mark.parametrize("members", [1, 3])
@pytest.mark.parametrize("control_affine", [True, False])
def test_refitting_the_state_normalisation_keeps_the_function_and_unclamps_far_states(members, control_affine):
    from sbrl.modules import NeuralSDEEnsemble

    torch.manual_seed(0)
    kwargs = dict(hidden=16, depth=2, control_affine=control_affine)
    sde = NeuralSDE(3, 2, **kwargs) if members == 1 else NeuralSDEEnsemble(3, 2, members=members, **kwargs)
    first = torch.randn(256, 3) * torch.tensor([1.0, 0.1, 2.0])
    sde.fit_normalization(first, torch.randn(256, 2), first + 0.05, dt=0.1)
    near, a = torch.randn(32, 3) * torch.tensor([1.0, 0.1, 2.0]) * 0.5, torch.randn(32, 2)   # within the old clip
    far = torch.tensor([[0.0, 5.0, 0.0]])                                  # 50 standard deviations of the first data on s2
    with torch.no_grad():
        before = sde.drift(near, a), sde.diffusion(near)
        far_before = sde.drift(far, a[:1])
        sde.refit_state_normalization(torch.cat([first, torch.randn(256, 3) * torch.tensor([1.0, 3.0, 2.0])]))
        torch.testing.assert_close(sde.drift(near, a), before[0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(sde.diffusion(near), before[1], atol=1e-5, rtol=1e-4)
        clipped_before = (far - first.mean(0)) / first.std(0)
        assert float(clipped_before[0, 1]) > sde.input_clip, "the far state was beyond the old clip"
        assert float(sde._state_input(far).abs().max()) < sde.input_clip, "and is inside the new one"
        assert not torch.allclose(sde.drift(far, a[:1]), far_before), "so the model now reads it instead of the clamp's edge"
    with pytest.raises(RuntimeError, match="fit_normalization first"):
        NeuralSDE(3, 2).refit_state_normalization(first)


def test_data_each_iteration_refits_the_state_normalisation_before_every_later_fit():
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    def state_scales(normalization: str) -> list[torch.Tensor]:
        real = make("sde2d", batch_size=8, seed=0)
        model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
        policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
        rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
        rb.extend(collect_transitions(real, 800))
        sizes = PhaseSizes(model_steps=5, model_normalization=normalization, barrier_steps=2, policy_steps=1,
                           policy_batch_size=4, imagined_episodes=4)
        stepper = SoftBarrierStepper(SDEModelLoss(model.sde, dt=model.dt), BarrierLoss(barrier, model, policy),
                                     SoftBarrierPolicyLoss(policy, barrier, model, horizon=5), rb, sizes, seed=0)
        scales = []
        for spread in (1.0, 4.0):
            wider = collect_transitions(real, 800)
            wider["observation"] = wider["observation"] * spread
            rb.extend(wider)
            stepper.step(None, None)
            scales.append(model.sde.state_norm.scale.clone())
        return scales

    frozen, refitted = state_scales("data"), state_scales("data_each_iteration")
    torch.testing.assert_close(frozen[1], frozen[0])
    assert bool((refitted[1] > 1.15 * refitted[0]).all()), "the second fit saw the wider states (those inside the model region)"
    with pytest.raises(ValueError, match="model_normalization"):
        PhaseSizes(model_normalization="each")


def test_the_newest_batch_is_scored_by_the_plain_nll_also_under_the_beta_nll():
    """model/heldout_nll is the plain NLL of the batch before the fit, not the (smaller) beta-weighted training loss."""
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    real = make("sde2d", batch_size=8, seed=0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
    policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(collect_transitions(real, 800))
    loss = SDEModelLoss(model.sde, dt=model.dt, beta=1.0)
    stepper = SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=5), rb,
                                 PhaseSizes(model_steps=5, barrier_steps=1, policy_steps=1, policy_batch_size=4, imagined_episodes=4), seed=0)
    batch = collect_transitions(real, 400)
    assert math.isnan(stepper.heldout_nll(batch)), "no score before the first fit"
    stepper.step(None, None)
    with torch.no_grad():
        plain, weighted = float(loss.nll(batch).mean()), float(loss(batch)["loss_model_nll"])
    assert abs(plain - weighted) > 1e-3, "the beta-NLL differs from the plain NLL here, so the test can tell them apart"
    assert stepper.heldout_nll(batch) == pytest.approx(plain, rel=1e-6)


def test_the_loss_scores_the_projected_step_mean():
    """With ``project`` the step's mean is mapped as the real step maps its state (rocket: the unit quaternion), and the
    NLL is the Gaussian's at that mean; with the kinematics prior the quaternion's mean is then the real step's exactly,
    where the unprojected mean misses it by the renormalisation."""
    from sbrl.control import reference_controller

    real = make("rocket", batch_size=8, seed=0)
    system = real.system
    data = collect_transitions(real, 320, policy=reference_controller(real))
    torch.manual_seed(0)
    sde = NeuralSDE(13, 3, hidden=16, depth=1, drift_prior=system.kinematics)
    sde.fit_normalization(data["observation"], data["action"], data["next", "observation"], system.dt)
    sde.drift = lambda state, action: system.kinematics(state)   # the networks add nothing: the drift is the prior
    plain, projected = SDEModelLoss(sde, dt=system.dt), SDEModelLoss(sde, dt=system.dt, project=system.project)
    s, a, nxt = data["observation"], data["action"], data["next", "observation"]
    with torch.no_grad():
        mean, std = sde.transition(s, a, system.dt)
        by_hand = gaussian_nll(nxt, system.project(mean), std).sum(-1)
        torch.testing.assert_close(projected.nll(data), by_hand)
        q_error = (system.project(mean) - nxt)[..., 6:10].abs().max()
        q_error_unprojected = (mean - nxt)[..., 6:10].abs().max()
        assert float(q_error) < 1e-5 < float(q_error_unprojected)
        assert float(projected.nll(data).mean()) < float(plain.nll(data).mean())
    with pytest.raises(TypeError, match="project must be a callable"):
        SDEModelLoss(sde, dt=system.dt, project="unit quaternion")


def test_the_newest_batch_is_scored_as_the_model_env_steps_also_when_the_likelihood_is_unprojected():
    """model/heldout_nll scores the step the model env takes (its mean mapped by the env's ``project``: rocket's unit
    quaternion), not the unprojected Gaussian the loss may train on, which no imagined step samples from."""
    from sbrl.control import reference_controller
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    real = make("rocket", batch_size=8, seed=0)
    system = real.system
    torch.manual_seed(0)
    model = SDEModelEnv.from_env(real, NeuralSDE(13, 3, hidden=16, depth=1, drift_prior=system.kinematics), batch_size=None, seed=0,
                                 project=system.project)
    policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(collect_transitions(real, 320, policy=reference_controller(real)))
    loss = SDEModelLoss(model.sde, dt=model.dt)   # trained on the unprojected mean (the tuning's likelihood)
    stepper = SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb,
                                 PhaseSizes(model_steps=5, barrier_steps=1, policy_steps=1, policy_batch_size=4, imagined_episodes=4), seed=0)
    stepper.step(None, None)
    batch = collect_transitions(real, 160, policy=reference_controller(real))
    with torch.no_grad():
        mean, std = model.transition(batch["observation"], batch["action"])   # the env's step: projected mean
        as_stepped = float(gaussian_nll(batch["next", "observation"], mean, std).sum(-1).mean())
        unprojected = float(loss.nll(batch).mean())
    assert abs(as_stepped - unprojected) > 1e-2, "the projection changes the score here, so the test can tell them apart"
    assert stepper.heldout_nll(batch) == pytest.approx(as_stepped, rel=1e-5)
    with torch.no_grad():
        assert float(loss.member_nll(batch, project=None).mean()) == pytest.approx(unprojected, rel=1e-6)
    with pytest.raises(TypeError, match="project must be a callable"):
        loss.member_nll(batch, project="unit quaternion")


def test_the_newest_batch_score_carries_its_standard_error_over_episodes():
    """model/heldout_nll_stderr is the clustered standard error of the logged mean, each of the batch's episodes a cluster."""
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from torchrl.collectors import Collector

    from sbrl.stats import clustered_mean_stderr
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    real = make("sde2d", batch_size=6, seed=0)
    torch.manual_seed(0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=16, depth=1), batch_size=None, seed=0)
    policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(collect_transitions(real, 300))
    loss = SDEModelLoss(model.sde, dt=model.dt)
    stepper = SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb,
                                 PhaseSizes(model_steps=5, barrier_steps=1, policy_steps=1, policy_batch_size=4, imagined_episodes=4), seed=0)
    out = stepper.step(None, None)
    assert math.isnan(out["model/heldout_nll_stderr"])   # no batch to score
    collector = Collector(real, None, frames_per_batch=60, total_frames=60)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == torch.Size([6, 10])
    scores = stepper.heldout_scores(batch)
    mean, stderr = scores["heldout_nll"], scores["heldout_nll_stderr"]
    with torch.no_grad():
        per_transition = loss.nll(batch)                                         # (episodes, steps)
    episode_means = per_transition.mean(-1)
    assert mean == pytest.approx(float(per_transition.mean()), rel=1e-5)
    per_coordinate = stepper.heldout_scores(batch, coordinates=True)["heldout_nll_coordinates"]
    assert len(per_coordinate) == real.system.state_dim and sum(per_coordinate) == pytest.approx(mean, rel=1e-5)
    # equal episode lengths: the clustered error is the episode means' spread over sqrt(episodes)
    assert stderr == pytest.approx(float(episode_means.std() / math.sqrt(6)), rel=1e-4)
    assert stderr != pytest.approx(float(per_transition.std() / math.sqrt(60)), rel=1e-2)
    assert clustered_mean_stderr(per_transition.reshape(-1), torch.arange(60)) == pytest.approx(
        float(per_transition.std() / math.sqrt(60)), rel=1e-4)
    assert stepper.heldout_scores(batch.reshape(-1))["heldout_nll_stderr"] == pytest.approx(float(per_transition.std() / math.sqrt(60)), rel=1e-4)
    with pytest.raises(ValueError, match="must be 1-D and of one shape"):
        clustered_mean_stderr(per_transition, torch.arange(60))


def test_a_checkpoint_from_before_a_loop_field_existed_resumes_and_other_sizes_are_refused_by_name():
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    def stepper(**sizes):
        real = make("sde2d", batch_size=4, seed=0)
        torch.manual_seed(0)
        model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=8, depth=1), batch_size=None, seed=0)
        policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
        rb = ReplayBuffer(storage=LazyTensorStorage(1000))
        return SoftBarrierStepper(SDEModelLoss(model.sde, dt=model.dt), BarrierLoss(barrier, model, policy),
                                  SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb, PhaseSizes(**sizes), seed=0)

    state = stepper().state_dict()
    del state["sizes"]["model_recent_share"]      # written before the field existed: it ran as the default does
    stepper().load_state_dict(state)
    with pytest.raises(ValueError, match=r"'model_recent_share': \(0.0, 0.25\)"):
        stepper(model_recent_share=0.25).load_state_dict(state)
    with pytest.raises(ValueError, match=r"'policy_steps': \(40, 7\)"):
        stepper(policy_steps=7).load_state_dict(state)


def test_the_newest_batch_score_splits_into_the_gap_to_the_true_density_and_the_noise_free_rest():
    """With the real system, model/heldout_nll_gap is the model's NLL on the noisy coordinates less the true density's
    (it falls towards 0 as the model learns), and model/heldout_nll_noise_free the rest of model/heldout_nll."""
    from sbrl.control import reference_controller
    from sbrl.modules import DeterministicPolicy, SoftBarrier
    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes, SoftBarrierStepper

    real = make("sde2d", batch_size=8, seed=0)
    system = real.system
    assert system.noisy_dims == (1,)
    torch.manual_seed(0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1, hidden=32, depth=2), batch_size=None, seed=0)
    policy, barrier = DeterministicPolicy.from_env(real, hidden=8), SoftBarrier.from_spec(real.safety_spec, hidden=8)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    controller = reference_controller(real)
    rb.extend(collect_transitions(real, 8000, policy=controller))
    loss = SDEModelLoss(model.sde, dt=model.dt)
    batch = collect_transitions(real, 800, policy=controller)
    gaps = []
    for steps in (5, 300):
        stepper = SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb,
                                     PhaseSizes(model_steps=steps, barrier_steps=1, policy_steps=1, policy_batch_size=4, imagined_episodes=4),
                                     seed=0, true_system=system)
        out = stepper.step(None, None)
        assert math.isnan(out["model/heldout_nll_gap"]) and math.isnan(out["model/heldout_nll_noise_free"])   # no batch to score
        scores = stepper.heldout_scores(batch)
        with torch.no_grad():
            per = loss.member_nll(batch, coordinates=True)[0]                      # (transitions, 2): s1 without noise, s2 with
            true = system.transition_nll(batch["observation"], batch["action"], batch["next", "observation"])[:, 0]
        assert scores["heldout_nll_gap"] == pytest.approx(float((per[:, 1] - true).mean()), rel=1e-5)
        assert scores["heldout_nll_noise_free"] == pytest.approx(float(per[:, 0].mean()), rel=1e-5)
        assert scores["heldout_nll"] == pytest.approx(scores["heldout_nll_noise_free"] + scores["heldout_nll_gap"] + float(true.mean()), rel=1e-5)
        gaps.append(scores["heldout_nll_gap"])
    # the expected KL divergence from the truth: large for a barely fitted model, near 0 for a fitted one
    # (measured: 1.50 after 5 steps, 0.012 after 300), while the NLL keeps falling on the noise-free s1
    assert gaps[0] > 1.0 and 0 <= gaps[1] < 0.05, gaps
    plain = SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb,
                               PhaseSizes(model_steps=1, barrier_steps=1, policy_steps=1, policy_batch_size=4, imagined_episodes=4), seed=0)
    assert sorted(plain.heldout_scores(batch)) == ["heldout_nll", "heldout_nll_mixture", "heldout_nll_stderr"]
    with pytest.raises(TypeError, match="true_system must be a sbrl.envs.ControlSystem"):
        SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb,
                           true_system=real)
    with pytest.raises(ValueError, match="true_system has 4 state coordinates but the model 2"):
        SoftBarrierStepper(loss, BarrierLoss(barrier, model, policy), SoftBarrierPolicyLoss(policy, barrier, model, horizon=3), rb,
                           true_system=make("cartpole").system)


def test_fit_model_with_linear_least_squares_ends_on_the_least_squares_linear_path():
    """Before and after the steps the linear path is solved: on a linear system the fit ends with the drift's
    error at least squares' (the network's share included), which the same steps without it do not reach."""
    torch.manual_seed(0)
    s, a = torch.randn(1024, 2), torch.randn(1024, 1)
    s2 = s + 0.1 * torch.cat((s[:, 1:], 3 * a - s[:, :1]), -1)
    rb = ReplayBuffer(storage=LazyTensorStorage(2000))
    rb.extend(TensorDict({"observation": s, "action": a, ("next", "observation"): s2}, [1024]))
    errors = {}
    for solve in (False, True):
        torch.manual_seed(1)
        sde = NeuralSDE(2, 1, hidden=16, depth=1)
        fit_model(SDEModelLoss(sde, dt=0.1), rb, steps=50, linear_least_squares=solve)
        with torch.no_grad():
            errors[solve] = float((s + 0.1 * sde.drift(s, a) - s2).pow(2).mean())
            if solve:       # solving again changes nothing: the fit ended on it
                before = sde.drift(s, a)
                sde.fit_linear_path(s, a, s2, dt=0.1)
                assert torch.allclose(sde.drift(s, a), before, atol=1e-5)
    assert errors[True] < 0.1 * errors[False], errors
    assert all(q.requires_grad for q in sde.drift_skip.parameters()), "the linear path is held during the steps only"
