"""sbrl envs and hooks inside a user's stock TorchRL trainer: state round trip, transformed envs, construction checks."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ObservationNorm, TransformedEnv
from torchrl.objectives import ClipPPOLoss
from torchrl.trainers import Trainer

from sbrl.envs import make
from sbrl.evaluation import SafetyEvaluationHook, evaluate_policy
from sbrl.modules import make_gaussian_actor, make_value_network


def stock_trainer(env, seed=0):
    torch.manual_seed(seed)
    actor, critic = make_gaussian_actor(env, hidden=16, depth=1), make_value_network(env, hidden=16, depth=1)
    loss = ClipPPOLoss(actor, critic)
    collector = Collector(env, actor, frames_per_batch=400, total_frames=800)
    trainer = Trainer(
        collector=collector, total_frames=800, frame_skip=1, optim_steps_per_batch=1, loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=1e-3), progress_bar=False, save_trainer_file=None,
    )
    return trainer, actor


def test_a_stock_trainer_over_a_plain_sbrl_env_round_trips_its_state_dict():
    trainer, actor = stock_trainer(make("sde2d", batch_size=4, seed=0))
    hook = SafetyEvaluationHook(make("sde2d"), actor, episodes=10)
    hook.register(trainer)
    hook()  # one evaluation, so the hook's count is not the default
    state = trainer.state_dict()
    fresh, fresh_actor = stock_trainer(make("sde2d", batch_size=4, seed=1), seed=1)
    fresh_hook = SafetyEvaluationHook(make("sde2d"), fresh_actor, episodes=10)
    fresh_hook.register(fresh)
    fresh.load_state_dict(state)  # the Collector loads the plain env's empty state strictly
    for a, b in zip(actor.parameters(), fresh_actor.parameters()):
        torch.testing.assert_close(a, b)
    assert fresh_hook.count == 1


def test_a_plain_env_still_refuses_a_state_of_another_system():
    env = make("sde2d")
    with pytest.raises(RuntimeError, match="Missing key"):
        env.load_state_dict({"system.action_low": torch.zeros(1)})


def test_the_evaluation_hook_takes_a_transformed_env_and_evaluates_through_its_transforms():
    base = make("sde2d", batch_size=4, seed=0)
    env = TransformedEnv(base, ObservationNorm(loc=0.0, scale=1.0, in_keys=["observation"], standard_normal=True))
    _, actor = stock_trainer(make("sde2d", batch_size=4, seed=0))
    hook = SafetyEvaluationHook(env, actor, episodes=20, seed=3)
    out = hook()
    # the identity normalisation leaves the policy's inputs as they are: the same numbers as on the base env
    assert out["eval/safe_rate"] == evaluate_policy(base, actor, episodes=20, seed=3).safe_rate
    assert out["eval/return_mean"] == pytest.approx(evaluate_policy(base, actor, episodes=20, seed=3).return_mean)


def test_the_evaluation_hook_rejects_another_env_at_construction():
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1")
    with pytest.raises(TypeError, match="must be a SafeControlEnv .* got GymEnv"):
        SafetyEvaluationHook(env, None)
    with pytest.raises(TypeError, match="TransformedEnv over GymEnv"):
        SafetyEvaluationHook(TransformedEnv(env), None)
