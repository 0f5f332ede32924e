"""The guided phase: a plan through the model, its tracker distilled into the policy in imagination, and its place in the loop."""

import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.envs import KnownModelEnv, make
from sbrl.modules import DeterministicPolicy, SoftBarrier
from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
from sbrl.control.trajectory import TrajectoryTracker
from sbrl.trainers.guide_phase import GuideConfig, GuidedCollectionPolicy, guide_policy, imagined_labels, plan_metrics, plan_through_model, track_plan
from sbrl.trainers.model_phase import collect_transitions
from sbrl.trainers.soft_barrier_stepper import PhaseSizes, SoftBarrierStepper

# sde2d: Su is s2 >= 1.7 (margin positive there); a cheap plan and fit
SMALL = dict(clearance=0.3, maxiter=20, episodes=50, label_noise=[0.0, 0.1], fit_steps=1500, fit_batch_size=512)


def sde2d_pieces(seed=0):
    torch.manual_seed(seed)
    real = make("sde2d", batch_size=8, seed=seed)
    known = KnownModelEnv.from_env(real, batch_size=None, seed=seed)
    return real, known, DeterministicPolicy.from_env(real, hidden=32)


def test_the_guided_policy_imitates_a_safe_tracker_of_a_plan_that_keeps_its_clearance():
    real, known, policy = sde2d_pieces()
    before = policy.module(known.safety_spec.sample_initial(64)).detach()
    result = guide_policy(known, policy, GuideConfig(**SMALL), generator=torch.Generator().manual_seed(0))
    m = result.metrics
    assert result.plan.feasible and m["plan_clearance"] >= 0.3 - 1e-6
    assert m["tracker_safe_rate"] == 1.0 and m["imagined_safe_rate"] >= 0.9
    # the policy now acts as the tracker does at the start of the plan, and no longer as before
    s0 = result.plan.states[:1].float()
    assert float((policy.module(s0).detach() - result.tracker.act(0, s0)).abs().max()) < 0.2 * float(known.action_high.max())
    assert not torch.allclose(before, policy.module(known.safety_spec.sample_initial(64)).detach())


def test_the_push_guess_pushes_away_from_the_unsafe_set():
    """On sde2d Su lies at large s2; the push whose rollout keeps further from it is the chosen guess."""
    real, known, policy = sde2d_pieces()
    config = GuideConfig(**dict(SMALL, maxiter=1))
    from sbrl.trainers import guide_phase

    spec = known.safety_spec.double()
    step = guide_phase.noise_free_step(known)
    start = spec.sample_initial(4096).mean(0).double()
    states, actions = guide_phase._guess(known, step, start, policy, config, None, spec.unsafe_margin)
    other = guide_phase._rollout(step, start, known.horizon, lambda t, s: -actions[t], known.action_low.double(), known.action_high.double())
    assert float(-spec.unsafe_margin(states[1:]).min()) > float(-spec.unsafe_margin(other[0][1:]).min())
    half = float((known.action_high - known.action_low).max()) / 2
    assert float(actions[0].abs().max()) == pytest.approx(0.4 * half) and float(actions[-1].abs().max()) == 0.0


def test_plan_through_model_checks_the_tracker_weights_against_the_system():
    real, known, policy = sde2d_pieces()
    with pytest.raises(ValueError, match="state_weights"):
        plan_through_model(known, GuideConfig(**dict(SMALL, maxiter=1, state_weights=[1.0, 1.0, 1.0])))


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(iterations=[-1]), "iterations"),
        (dict(clearance=-0.1), "clearance"),
        (dict(action_share=0.0), "action_share"),
        (dict(guess="random"), "guess='random' is unknown"),
        (dict(label_noise=[]), "label_noise"),
        (dict(push_share=2.0), "push_share"),
        (dict(fit_steps=0), "fit_steps"),
        (dict(hold_within=0.0), "hold_within"),
        (dict(hold_within=0.05, hold_start="last"), "hold_start='last' is unknown"),
        (dict(imagined_runs="unsafe"), "imagined_runs='unsafe' is unknown"),
    ],
)
def test_bad_guide_configs_are_rejected_with_the_value(bad, match):
    with pytest.raises(ValueError, match=match):
        GuideConfig(**bad)


def test_hold_start_first_holds_a_plan_that_leaves_the_rest_point_from_its_first_arrival():
    known = KnownModelEnv.from_env(make("cartpole"), batch_size=None, seed=0)
    states, actions = torch.zeros(101, 4, dtype=torch.float64), torch.zeros(100, 1, dtype=torch.float64)
    states[:3, 1] = torch.tensor([-0.55, -0.3, -0.1])
    states[40:80, 1] = torch.linspace(-0.5, -2.4, 40, dtype=torch.float64)                    # near upright (0.05 pi) from step 2, away from 40 to 79
    holds = {start: track_plan(known, GuideConfig(hold_within=0.05, hold_start=start), states, actions).hold_from
             for start in ("settled", "first")}
    assert holds == {"settled": 80, "first": 2}


def test_with_hold_within_the_tracker_rests_where_the_plan_settles_and_every_tracker_of_the_plan_holds_alike():
    known = KnownModelEnv.from_env(make("sde2d"), batch_size=None, seed=0)
    config = GuideConfig(clearance=0.3, maxiter=20, hold_within=0.05)
    plan, tracker = plan_through_model(known, config)
    assert tracker.hold_from is not None and 0 < tracker.hold_from < known.horizon
    assert torch.allclose(tracker.states[tracker.hold_from:], tracker.states[-1])        # the tail rests at one state
    assert not torch.allclose(plan.states[tracker.hold_from:].float(), plan.states[-1].float())  # where the plan itself still moved
    again = track_plan(known, config, plan.states, plan.actions)
    assert again.hold_from == tracker.hold_from and torch.allclose(again.gains, tracker.gains)
    assert plan_metrics(known, plan, tracker, 20)["hold_from"] == tracker.hold_from
    assert plan_through_model(known, GuideConfig(clearance=0.3, maxiter=20))[1].hold_from is None


def guided_loop(guide):
    """sde2d's real env and policy, and a maker of short loops (the known model) with ``guide`` and a given collection policy."""
    real, known, policy = sde2d_pieces()
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(collect_transitions(real, 400))
    barrier = SoftBarrier.from_spec(real.safety_spec, hidden=8)
    sizes = PhaseSizes(barrier_steps=2, policy_steps=2, policy_batch_size=8, imagined_episodes=4)

    def stepper(collection=None, guide=guide, iterations=None):
        return SoftBarrierStepper(None, BarrierLoss(barrier, known, policy), SoftBarrierPolicyLoss(policy, barrier, known, horizon=10),
                                  rb, sizes, seed=0, guide=guide, collection=collection, iterations=iterations)

    return real, known, policy, stepper


def test_a_guided_iteration_replaces_the_policy_phase_and_the_next_plan_starts_from_the_last():
    real, known, policy, stepper = guided_loop(GuideConfig(**dict(SMALL, iterations=[0, 2], guess="previous")))
    loop = stepper()
    first = loop.step(None, None)
    assert "guide/imagined_safe_rate" in first.keys() and not any(k.startswith("policy/") for k in first.keys())
    plan = loop.last_plan
    second = loop.step(None, None)
    assert any(k.startswith("policy/") for k in second.keys()) and not any(k.startswith("guide/") for k in second.keys())
    # a resumed loop carries the plan that the next guided iteration starts from
    resumed = stepper()
    resumed.load_state_dict(loop.state_dict())
    assert resumed.iteration == 2 and torch.equal(resumed.last_plan[0], plan[0])
    third = resumed.step(None, None)
    assert third["guide/plan_clearance"] >= 0.3 - 1e-6
    with pytest.raises(TypeError, match="GuideConfig"):
        stepper(guide={"iterations": [0]})


def test_the_planner_smooths_a_norm_reward_only_near_its_kink():
    from sbrl.trainers.guide_phase import planner_reward

    spec = make("cartpole").safety_spec
    far = torch.tensor([[3.0, 4.0, 1.0, 1.0]])
    assert planner_reward(spec, 0.0) == spec.reward
    smoothed = planner_reward(spec, 0.05)
    assert float(smoothed(far, torch.zeros(1, 1))) == pytest.approx(float(spec.reward(far, torch.zeros(1, 1))), abs=0.05)
    at_zero = torch.zeros(1, 4, requires_grad=True)
    (grad,) = torch.autograd.grad(smoothed(at_zero, torch.zeros(1, 1)).sum(), at_zero)
    assert float(smoothed(at_zero.detach(), torch.zeros(1, 1))) == 0.0 and torch.isfinite(grad).all() and float(grad.abs().max()) == 0.0


def test_a_tracker_acts_at_a_step_per_state_as_at_each_step_alone():
    real, known, policy = sde2d_pieces()
    _, tracker = plan_through_model(known, GuideConfig(**SMALL))
    states, steps = known.safety_spec.sample_initial(5), torch.tensor([0, 3, 7, 1000, 3])
    rows = torch.stack([tracker.act(int(t), s[None])[0] for t, s in zip(steps, states)])
    assert torch.allclose(tracker.act(steps, states), rows)
    with pytest.raises(ValueError, match="one step per state"):
        tracker.act(steps[:3], states)
    copy = TrajectoryTracker.from_buffers(tracker.state_dict())
    assert torch.equal(copy.act(steps, states), tracker.act(steps, states))


def test_with_real_distillation_the_tracker_collects_the_next_batches_and_the_policy_learns_their_labels():
    real, known, policy, stepper = guided_loop(GuideConfig(**dict(SMALL, iterations=[0], distil_on="real")))  # two shares: two batches

    def batch(collection):
        return real.rollout(real.horizon, collection, break_when_any_done=False)

    collection = GuidedCollectionPolicy(policy)
    loop = stepper(collection)
    first = loop.step(None, None)
    assert first["guide/tracker_safe_rate"] == 1.0 and "guide/fit_mse" not in first.keys()
    assert not any(k.startswith("policy/") for k in first.keys()) and collection.armed and loop.armed_share == 0.0
    tracked = batch(collection)
    start = tracked["observation"][:, 0]
    assert torch.allclose(tracked["action"][:, 0], loop.tracker.act(0, start))  # the first share is 0: the tracker itself
    second = loop.step(None, tracked)
    assert not any(k.startswith("policy/") for k in second.keys()) and loop.armed_share == 0.1
    assert {k for k in second.keys() if k.startswith("guide/")} == {"guide/tracked_unsafe_share", "guide/replans"}
    saved = loop.state_dict()
    third = loop.step(None, batch(collection))
    assert third["guide/labelled_states"] == 2 * 8 * real.horizon and not collection.armed
    assert float((policy.module(start).detach() - loop.last_plan[1][0].float()).abs().max()) < 0.2 * float(known.action_high.max())
    assert any(k.startswith("policy/") for k in loop.step(None, batch(collection)).keys())
    # a run killed between the tracker's batches resumes armed, with the labels it had
    again = GuidedCollectionPolicy(policy)
    resumed = stepper(again)
    resumed.load_state_dict(saved)
    assert again.armed and resumed.armed_share == 0.1 and resumed.shares_left == []
    assert torch.equal(resumed.labelled[0][0], tracked["observation"].transpose(0, 1).reshape(-1, 2))  # recorded step by step
    assert torch.equal(resumed.labelled[0][2], torch.arange(real.horizon).repeat_interleave(8))
    with pytest.raises(ValueError, match="exactly when"):
        stepper(None)


def test_with_barrier_rests_the_barrier_trains_only_once_the_policy_is_fitted():
    real, known, policy, stepper = guided_loop(GuideConfig(**dict(SMALL, iterations=[0], distil_on="real", barrier_rests=True)))
    collection = GuidedCollectionPolicy(policy)
    loop = stepper(collection)
    barrier = loop.barrier_loss.barrier
    start = [p.detach().clone() for p in barrier.parameters()]

    def unchanged():
        return all(torch.equal(a, b) for a, b in zip(start, barrier.parameters()))

    planned = loop.step(None, None)                                                  # plans; the tracker collects next
    tracked = loop.step(None, real.rollout(real.horizon, collection, break_when_any_done=False))
    assert not any(k.startswith("barrier/") for k in [*planned.keys(), *tracked.keys()]) and unchanged()
    fitted = loop.step(None, real.rollout(real.horizon, collection, break_when_any_done=False))   # the last share: the fit
    assert "guide/fit_mse" in fitted.keys() and "barrier/loss" in fitted.keys() and not unchanged()
    _, _, other, plain = guided_loop(GuideConfig(**dict(SMALL, iterations=[0], distil_on="real")))
    assert "barrier/loss" in plain(GuidedCollectionPolicy(other)).step(None, None).keys()   # by default it trains from the first iteration
    with pytest.raises(ValueError, match="barrier_rests=true .* needs algo.guide.distil_on=real or both"):
        GuideConfig(barrier_rests=True)


def test_a_tracked_batch_above_the_unsafe_share_replans_and_the_last_iteration_distils_what_was_collected():
    guide = GuideConfig(**dict(SMALL, iterations=[0], distil_on="real", replans=2, replan_above=0.25))
    real, known, policy, stepper = guided_loop(guide)
    collection = GuidedCollectionPolicy(policy)
    loop = stepper(collection, iterations=4)

    def batch(unsafe_envs):  # the tracker's real batch, its first unsafe_envs episodes marked as entering Su
        out = real.rollout(real.horizon, collection, break_when_any_done=False)
        out["next", "cost"][:unsafe_envs, -1] = 1.0
        return out

    loop.step(None, None)
    kept = loop.step(None, batch(2))  # 2 of 8 unsafe: at the threshold, the plan stands
    assert kept["guide/tracked_unsafe_share"] == 0.25 and kept["guide/replans"] == 0 and "guide/tracker_safe_rate" not in kept.keys()
    assert len(loop.labelled) == 1 and loop.armed_share == 0.1
    replanned = loop.step(None, batch(3))  # 3 of 8: its labels are dropped and the model plans again
    assert replanned["guide/replans"] == 1 and "guide/tracker_safe_rate" in replanned.keys() and "guide/fit_mse" not in replanned.keys()
    assert loop.labelled == [] and loop.armed_share == 0.0 and loop.shares_left == [0.1] and collection.armed
    assert loop.state_dict()["guide_replans"] == 1
    last = loop.step(None, batch(8))  # the run's last iteration: no batch left for a new plan, so the new plan's one batch is distilled
    assert last["guide/replans"] == 1 and last["guide/labelled_states"] == 8 * real.horizon and not collection.armed
    resumed = stepper(GuidedCollectionPolicy(policy), iterations=4)
    resumed.load_state_dict(loop.state_dict())
    assert resumed.replans_done == 1
    with pytest.raises(ValueError, match="replans=1 needs"):
        GuideConfig(replans=1)
    with pytest.raises(ValueError, match="replan_above"):
        GuideConfig(distil_on="real", replan_above=1.0)


def test_distilling_on_both_adds_the_trackers_imagined_runs_through_the_model_to_its_real_ones():
    real, known, policy, stepper = guided_loop(GuideConfig(**dict(SMALL, iterations=[0], distil_on="both", label_noise=[0.0])))
    collection = GuidedCollectionPolicy(policy)
    loop = stepper(collection)
    assert "guide/fit_mse" not in loop.step(None, None).keys() and collection.armed  # the plan's tracker collects the next batch
    out = loop.step(None, real.rollout(real.horizon, collection, break_when_any_done=False))
    per_batch = 8 * real.horizon
    assert out["guide/real_labelled_states"] == per_batch and out["guide/labelled_states"] == per_batch + 50 * real.horizon
    assert out["guide/tracker_imagined_safe_rate"] == 1.0 and not collection.armed



def test_imagined_runs_safe_keeps_only_the_trackers_runs_that_stay_out_of_su():
    real, known, policy = sde2d_pieces()
    config = GuideConfig(**dict(SMALL, label_noise=[0.0, 3.0], episodes=200))
    _, tracker = plan_through_model(known, config)
    every, _, safe_rate = imagined_labels(known, tracker, config, torch.Generator().manual_seed(0))
    kept, labels, _ = imagined_labels(known, tracker, GuideConfig(**dict(SMALL, label_noise=[0.0, 3.0], episodes=200, imagined_runs="safe")),
                                      torch.Generator().manual_seed(0))
    T = known.horizon
    assert every.shape[0] == 2 * 200 * T and labels.shape[0] == kept.shape[0] and kept.shape[0] % T == 0
    assert safe_rate > 0.9 and kept.shape[0] < every.shape[0]                # the tracker's own runs safe, the widely perturbed ones not all
    margin = known.safety_spec.unsafe_margin                                   # positive in Su
    assert float(margin(every).amax()) > 0 >= float(margin(kept).amax())


def test_dagger_rounds_add_the_policys_own_states_where_the_tracker_is_linear_and_fit_again():
    real, known, policy = sde2d_pieces()
    config = GuideConfig(**dict(SMALL, dagger_rounds=1, dagger_fit_steps=200))
    out = guide_policy(known, policy, config, generator=torch.Generator().manual_seed(0)).metrics
    dart = len(SMALL["label_noise"]) * SMALL["episodes"] * known.horizon
    assert 0 < out["dagger_kept_share"] <= 1
    assert out["labelled_states"] == dart + round(out["dagger_kept_share"] * SMALL["episodes"] * known.horizon)
    assert out["imagined_safe_rate"] > 0.9
    with pytest.raises(ValueError, match="dagger_rounds"):
        GuideConfig(dagger_rounds=-1)


def test_refitted_gains_label_the_imagined_runs_and_the_dagger_rounds_at_the_fit(monkeypatch):
    import sbrl.trainers.soft_barrier_stepper as stepper_module

    guide = GuideConfig(**dict(SMALL, iterations=[0], distil_on="both", label_noise=[0.0], fit_gains="refitted", dagger_rounds=1,
                               dagger_fit_steps=100))
    real, known, policy, stepper = guided_loop(guide)
    solved, original = [], stepper_module.track_plan

    def spy(*args):
        solved.append(original(*args))
        return solved[-1]

    monkeypatch.setattr(stepper_module, "track_plan", spy)
    collection = GuidedCollectionPolicy(policy)
    loop = stepper(collection)
    loop.step(None, None)
    collected_by = collection.tracker
    out = loop.step(None, real.rollout(real.horizon, collection, break_when_any_done=False))
    assert len(solved) == 1 and solved[0] is not collected_by and torch.allclose(solved[0].gains, collected_by.gains)  # the known model: same gains
    assert out["guide/labelled_states"] > out["guide/real_labelled_states"] + 50 * real.horizon and 0 < out["guide/dagger_kept_share"] <= 1
    for bad, match in ((dict(fit_gains="refitted"), "needs algo.guide.distil_on"), (dict(fit_gains="new"), "fit_gains='new' is unknown"),
                       (dict(distil_on="real", relabel_real=True), "needs algo.guide.fit_gains=refitted")):
        with pytest.raises(ValueError, match=match):
            GuideConfig(**bad)


def test_relabel_real_labels_the_tracked_states_by_the_refitted_tracker_at_their_steps(monkeypatch):
    import dataclasses

    import sbrl.trainers.soft_barrier_stepper as stepper_module

    guide = GuideConfig(**dict(SMALL, iterations=[0], distil_on="real", label_noise=[0.0], fit_gains="refitted", relabel_real=True))
    real, known, policy, stepper = guided_loop(guide)
    original, other, fitted = stepper_module.track_plan, [], []

    def stiffer(model_env, config, states, actions):  # a refitted tracker that differs from the collecting one
        other.append(original(model_env, dataclasses.replace(config, state_weights=[50.0, 50.0]), states, actions))
        return other[-1]

    monkeypatch.setattr(stepper_module, "track_plan", stiffer)
    monkeypatch.setattr(stepper_module, "imitate_tracker", lambda env, pol, tracker, states, labels, *rest: fitted.append((states, labels)) or {})
    collection = GuidedCollectionPolicy(policy)
    loop = stepper(collection)
    loop.step(None, None)
    tracked = real.rollout(real.horizon, collection, break_when_any_done=False)
    loop.step(None, tracked)
    (states, labels), = fitted
    steps = torch.arange(real.horizon).repeat_interleave(8)                  # recorded step by step, 8 envs each
    assert torch.equal(states, tracked["observation"].transpose(0, 1).reshape(-1, 2))
    assert torch.allclose(labels, other[0].act(steps, states)) and not torch.allclose(labels, tracked["action"].transpose(0, 1).reshape(-1, 1))
