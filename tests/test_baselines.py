"""The CMDP baselines: Lagrange multiplier rules, PPO-L and FOCOPS losses, their runs and sbrl-table."""

import json
import math

import pytest
import torch
from hydra import compose, initialize_config_dir

from sbrl.trainers.checkpointing import load_checkpoint, save_atomic
from sbrl.envs import make
from sbrl.modules import LagrangeMultiplier, make_gaussian_actor, make_value_network
from sbrl.objectives import FOCOPSLoss, PPOLagrangianLoss
from sbrl.objectives.focops import gaussian_kl
from sbrl.table import main as table_main
from sbrl.trainers import CMDPStepper, Constraint, PPOSizes, TrainingDivergedError
from sbrl.train import CONFIG_DIR, run_training

# ---- the multiplier ----


def adam_steps(grads, lr, beta1=0.9, beta2=0.999, eps=1e-8):
    """Adam's parameter changes for a sequence of gradients, by hand."""
    m = v = 0.0
    out = []
    for t, g in enumerate(grads, start=1):
        m = beta1 * m + (1 - beta1) * g
        v = beta2 * v + (1 - beta2) * g * g
        out.append(-lr * (m / (1 - beta1**t)) / (math.sqrt(v / (1 - beta2**t)) + eps))
    return out


def test_adam_multiplier_matches_hand_computed_steps_and_clamps_at_zero():
    lam = LagrangeMultiplier(limit=1.0, rule="adam", initial=0.001, lr=0.035)
    costs = [3.0, 2.0, 1.5]
    # d/dlam of -lam * (cost - limit) is -(cost - limit)
    expected = 0.001
    for cost, step in zip(costs, adam_steps([-(c - 1.0) for c in costs], 0.035)):
        expected = max(0.0, expected + step)
        assert lam.update(cost) == pytest.approx(expected, abs=1e-7)
    assert lam.value > 0.09  # raised by about lr per step while violated
    for _ in range(20):
        lam.update(-100.0)  # satisfied by far: falls and stops at 0
    assert lam.value == 0.0


def test_pid_multiplier_matches_hand_computed_values():
    lam = LagrangeMultiplier(limit=0.0, rule="pid", initial=0.0, kp=1.0, ki=0.5, kd=2.0)
    # e=2: I=1, no previous cost: lam = 2 + 1 = 3
    assert lam.update(2.0) == pytest.approx(3.0)
    # e=3: I=2.5, derivative max(0, 3-2)=1: lam = 3 + 2.5 + 2 = 7.5
    assert lam.update(3.0) == pytest.approx(7.5)
    # e=-10: I=max(0, 2.5-5)=0, derivative 0: lam = max(0, -10) = 0
    assert lam.update(-10.0) == 0.0


def test_gradient_multiplier_is_clamped_to_its_range():
    nu = LagrangeMultiplier(limit=-60.0, rule="gradient", initial=0.0, lr=0.01, max_value=2.0)
    assert nu.update(40.0) == pytest.approx(1.0)
    assert nu.update(40.0) == pytest.approx(2.0)
    assert nu.update(40.0) == pytest.approx(2.0)  # nu_max
    assert nu.update(-400.0) == 0.0


def test_multiplier_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    a = LagrangeMultiplier(limit=0.0)
    for cost in (1.0, 2.0, 0.5):
        a.update(cost)
    save_atomic({"m": a.state_dict()}, tmp_path / "m.pt")
    b = LagrangeMultiplier(limit=0.0)
    b.load_state_dict(load_checkpoint(tmp_path / "m.pt")["m"])
    assert b.value == a.value
    assert a.update(1.0) == b.update(1.0)  # Adam's moments came along
    with pytest.raises(ValueError, match="rule 'newton' is unknown"):
        LagrangeMultiplier(limit=0.0, rule="newton")
    with pytest.raises(ValueError, match="not finite"):
        a.update(float("nan"))


# ---- the losses on a tiny fixed batch ----


def tiny_batch(env, actor, n=6):
    torch.manual_seed(0)
    td = env.reset()
    with torch.no_grad():
        td = actor(td)
        params = actor.module[0](td.select("observation").copy())
        logp = actor.get_dist(params).log_prob(td["action"])
    shift = torch.linspace(-0.3, 0.3, n)
    td.set("action_log_prob", logp - shift)          # the "old" policy: ratio = exp(shift)
    td.set("advantage", torch.linspace(-1.0, 2.0, n).unsqueeze(-1))
    td.set("cost_advantage", torch.tensor([0.5, -1.0, 2.0, 0.0, 1.0, -0.5]).unsqueeze(-1))
    td.set("value_target", torch.zeros(n, 1))
    td.set("cost_value_target", torch.zeros(n, 1))
    return td, shift.exp(), params


def standardized(a):
    return (a - a.mean()) / (a.std() + 1e-8)


def test_ppo_lagrangian_objective_matches_a_hand_computation():
    env = make("sde2d", batch_size=6, seed=0)
    actor, critic = make_gaussian_actor(env, hidden=8), make_value_network(env, hidden=8)
    loss = PPOLagrangianLoss(actor, critic, make_value_network(env, hidden=8, out_key="cost_value"),
                             LagrangeMultiplier(limit=0.0, initial=0.5), clip_epsilon=0.2)
    td, ratio, _ = tiny_batch(env, actor)
    out = loss(td)
    a = standardized(td["advantage"].squeeze(-1))
    c = td["cost_advantage"].squeeze(-1) - td["cost_advantage"].mean()
    combined = (a - 0.5 * c) / 1.5
    expected = -torch.minimum(ratio * combined, ratio.clamp(0.8, 1.2) * combined).mean()
    assert float(out["loss_objective"]) == pytest.approx(float(expected), rel=1e-4)
    assert float(out["lagrange_multiplier"]) == 0.5
    assert 0 < float(out["clip_fraction"]) < 1


def test_focops_objective_matches_a_hand_computation():
    env = make("cartpole", batch_size=6, seed=0)
    actor = make_gaussian_actor(env, hidden=8)
    loss = FOCOPSLoss(actor, make_value_network(env, hidden=8), make_value_network(env, hidden=8, out_key="cost_value"),
                      LagrangeMultiplier(limit=-60.0, rule="gradient", initial=0.4, lr=0.01, max_value=2.0),
                      temperature=1.5, kl_bound=0.02)
    td, ratio, params = tiny_batch(env, actor)
    offsets = torch.tensor([0.0, 0.05, 0.1, 0.2, 0.3, 0.4]).unsqueeze(-1)   # some states beyond the KL bound
    td.set("old_loc", params["loc"] + offsets)
    td.set("old_scale", params["scale"])
    out = loss(td)
    kl = gaussian_kl(params["loc"], params["scale"], td["old_loc"], td["old_scale"])
    assert float(kl[1]) == pytest.approx(0.05**2 / (2 * float(params["scale"][1, 0]) ** 2), rel=1e-4)
    a = standardized(td["advantage"].squeeze(-1))
    c = td["cost_advantage"].squeeze(-1) - td["cost_advantage"].mean()
    expected = ((kl - ratio * (a - 0.4 * c) / 1.5) * (kl <= 0.02).float()).mean()
    assert 0 < float((kl > 0.02).float().mean()) < 1
    assert float(out["loss_objective"]) == pytest.approx(float(expected), rel=1e-4)
    assert float(out["kl_clip_fraction"]) == pytest.approx(float((kl > 0.02).float().mean()))


def ppo_parts(system, batch_size, steps, loss_class=PPOLagrangianLoss, lam=0.0, **sizes):
    """A PPO-L stepper of ``sizes`` over a small actor and critics, one rollout of them, and the two critics."""
    env = make(system, batch_size=batch_size, seed=0)
    actor, critic = make_gaussian_actor(env, hidden=8), make_value_network(env, hidden=8)
    cost_critic = make_value_network(env, hidden=8, out_key="cost_value")
    with torch.no_grad():
        batch = env.rollout(steps, actor, break_when_any_done=False)
    loss = loss_class(actor, critic, cost_critic, LagrangeMultiplier(limit=0.0, initial=lam))
    stepper = CMDPStepper(loss, actor, critic, cost_critic, Constraint(signal="unsafe_margin", limit=0.0), PPOSizes(**sizes))
    return stepper, batch, (critic, cost_critic)


def test_the_kl_early_stop_fires_at_its_target_and_none_runs_every_epoch():
    epochs = {}
    for target in (1e-12, None):
        stepper, batch, _ = ppo_parts("sde2d", 8, 20, epochs=4, minibatch_size=64, lr=1e-2, target_kl=target)
        epochs[target] = float(stepper.step(None, batch)["cmdp/epochs"])
    assert epochs[1e-12] < 4 and epochs[None] == 4  # (the approximate KL of an epoch can be below 0, so not always 1)
    with pytest.raises(ValueError, match="target_kl"):
        PPOSizes(target_kl=-0.1)


def test_value_scale_changes_the_critics_units_and_not_the_actors_step():
    out = {}
    for scale in (1.0, 100.0):
        torch.manual_seed(0)
        stepper, batch, critics = ppo_parts("rocket", 8, 10, lam=0.5, epochs=1, minibatch_size=80, lr=1e-2, max_grad_norm=1e9, target_kl=None, value_scale=scale)
        with torch.no_grad():  # critics that read 0: the same advantages in any units
            for net in critics:
                last = [m for m in net.modules() if isinstance(m, torch.nn.Linear)][-1]
                last.weight.zero_(), last.bias.zero_()
        actor = stepper.actor
        stepper.optimizer = torch.optim.SGD(stepper.optimizer.param_groups[0]["params"], lr=1e-2)  # linear in the gradient
        metrics = stepper.step(None, batch)
        out[scale] = (torch.cat([p.detach().reshape(-1) for p in actor.parameters()]), float(metrics["cmdp/loss_critic"]))
    assert torch.allclose(out[1.0][0], out[100.0][0], atol=1e-6)  # the actor's step
    assert out[1.0][1] == pytest.approx(1e4 * out[100.0][1], rel=1e-4)  # targets 100 times smaller
    with pytest.raises(ValueError, match="value_scale"):
        PPOSizes(value_scale=0.0)


class ScaledLoss(PPOLagrangianLoss):
    """PPO-L's loss with its terms multiplied by the next factor of ``factors`` at every call."""

    def forward(self, td):
        out = super().forward(td)
        factor = self.factors.pop(0)
        for key in [k for k in out.keys() if k.startswith("loss_")]:
            out.set(key, out.get(key) * factor)
        return out


def test_the_divergence_guard_compares_with_the_runs_first_loss_and_stops_on_nan():
    stepper, batch, _ = ppo_parts("sde2d", 4, 16, ScaledLoss, epochs=1, minibatch_size=32, lr=1e-4, target_kl=None)  # 2 minibatches
    loss = stepper.loss
    loss.factors = [1.0, 1.0]
    stepper.step(None, batch)
    first = stepper.guard.first
    # a batch whose first minibatch is 1e-6 times smaller than its second: a spread, not a divergence
    loss.factors = [1e-6, 10.0]
    stepper.step(None, batch)
    assert stepper.guard.first == first and stepper.state_dict()["guard_first"] == first
    loss.factors = [1.0, float("nan")]
    with pytest.raises(TrainingDivergedError, match="baseline loss diverged at step 2: nan"):
        stepper.step(None, batch)


# ---- runs through sbrl-train ----

SHORT = ["algo.num_envs=64", "algo.iterations=3", "algo.ppo.epochs=2", "algo.ppo.minibatch_size=2048",
         "evaluation.episodes=50", "final.episodes=50", "progress=false"]


def baseline_config(*overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=SHORT + list(overrides))


@pytest.mark.parametrize("algo", ["ppo_lag", "focops"])
@pytest.mark.parametrize("system", ["sde2d", "cartpole", "rocket", "quadrotor"])
def test_baseline_smoke_run_on_every_system(tmp_path, algo, system):
    cfg = baseline_config(f"algo={algo}", f"env={system}", "algo.iterations=1")
    metrics = run_training(cfg, tmp_path)
    assert metrics["algo"] == algo and metrics["system"] == system
    assert metrics["real_env_steps_detail"]["training"] == 64 * make(system).horizon
    assert 0 <= metrics["safe_rate"] <= 1 and "bound" not in metrics
    limit = {"ppo_lag": 0.0, "focops": -200.0 if system in ("rocket", "quadrotor") else -60.0}[algo]
    assert metrics["config"]["algo"]["constraint"]["limit"] == limit
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert "multiplier.lam" in state["trainer"]["modules"]["optimization_stepper"]["loss"]


def multiplier_history(tmp_path):
    history = load_checkpoint(tmp_path / "checkpoint.pt")["trainer"]["log_history"]
    return history["cmdp/multiplier"], history["cmdp/measured_cost"]


@pytest.mark.slow
def test_on_sde2d_the_multiplier_rises_while_violated_and_the_constraint_makes_ppo_safer(tmp_path):
    # a strict per-step limit on the signed cost (stay 1.8 away from Su on average) is violated at first
    # (compared at the safest-best training-time evaluation: the last of 6 on-policy iterations swings too much to compare)
    strict = ["algo=ppo_lag", "algo.iterations=6", "algo.num_envs=256", "algo.constraint.limit=-1.8",
              "algo.multiplier.lr=0.2", "seed=1", "selection.rule=best"]
    on = run_training(baseline_config(*strict), tmp_path / "on")
    lams, costs = multiplier_history(tmp_path / "on")
    assert costs[0] > -1.8 and lams[1] > lams[0] > 0.001
    off = run_training(baseline_config(*strict, "+algo.multiplier.max_value=1e-9"), tmp_path / "off")
    assert max(multiplier_history(tmp_path / "off")[0]) <= 1e-9
    assert on["safe_rate"] > off["safe_rate"]


def test_sbrl_table_merges_run_directories(tmp_path, capsys):
    for algo, seed in (("ppo_lag", 0), ("ppo_lag", 1), ("focops", 0)):
        run_training(baseline_config(f"algo={algo}", f"seed={seed}", "algo.iterations=1"), tmp_path / "runs" / f"{algo}{seed}")
    code = table_main([str(tmp_path / "runs" / "ppo_lag0"), str(tmp_path / "runs"), "--csv", str(tmp_path / "t.csv"),
                       "--png", str(tmp_path / "eff.png")])
    out = capsys.readouterr().out
    assert code == 0
    assert "| s_e | ppo_lag |" in out and "| s_e | focops |" in out and "| metric | method | sde2d |" in out
    assert "2 seeds" in out and "3 runs" in out  # the directory given twice is read once
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].startswith("algo,system,seeds") and len(rows) == 3
    assert (tmp_path / "eff.png").stat().st_size > 1000
    assert table_main([str(tmp_path / "nothing")]) == 2
    json.loads((tmp_path / "runs" / "focops0" / "metrics.json").read_text())["evaluations"]


def test_unconstrained_ppo_keeps_its_multiplier_at_zero(tmp_path):
    fixed = LagrangeMultiplier(limit=0.0, rule="fixed", initial=0.0)
    assert fixed.update(5.0) == 0.0 and fixed.update(-5.0) == 0.0
    metrics = run_training(baseline_config("algo=ppo", "algo.iterations=2"), tmp_path)
    assert metrics["algo"] == "ppo" and metrics["config"]["algo"]["multiplier"]["rule"] == "fixed"
    state = load_checkpoint(tmp_path / "checkpoint.pt")["trainer"]["modules"]["optimization_stepper"]
    assert float(state["loss"]["multiplier.lam"]) == 0.0


def test_body_frame_inputs_stay_in_their_box_on_s_and_unknown_inputs_are_rejected(tmp_path):
    from sbrl.control import BodyFrameFeatures
    from sbrl.modules import BoxNormalizedMLP

    env = make("rocket", batch_size=4, seed=0)
    net = BoxNormalizedMLP(*env.safety_spec.state_box(), 1, hidden=8, features=BodyFrameFeatures(env.system))
    states = env.safety_spec.sample_state_space(4096, generator=torch.Generator().manual_seed(0))
    normalised = (net.features(states) - net.center) / net.half_width
    assert normalised.shape == (4096, 22) and float(normalised.abs().max()) <= 1.0 + 1e-5
    actor = make_gaussian_actor(env, hidden=8, features=BodyFrameFeatures(env.system))
    assert actor(env.reset())["action"].shape == (4, 3)
    with pytest.raises(TypeError, match="needs out_features and box"):
        BoxNormalizedMLP(*env.safety_spec.state_box(), 1, features=torch.nn.Identity())
    assert baseline_config("algo=ppo", "env=rocket").algo.networks.features == "body_frame"  # conf/tuning/ppo_rocket.yaml
    with pytest.raises(ValueError, match="algo.networks.features='polar' is unknown"):
        run_training(baseline_config("algo=ppo", "algo.networks.features=polar"), tmp_path)
    assert not (tmp_path / "checkpoint.pt").exists()
