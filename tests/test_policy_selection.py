"""The rule that picks the reported policy: the best safe J, the safest when none is safe, or the last."""

from types import SimpleNamespace

import pytest
import torch
from torch import nn

from sbrl.trainers import PolicySelection


def run_selection(rule, evaluations, min_safe_rate=0.999):
    """Feed evaluations (safe rate, J) one per iteration; the policy's weight records the iteration."""
    evaluation = SimpleNamespace(last=None)
    policy = nn.Linear(1, 1)
    selection = PolicySelection(evaluation, policy, nn.Linear(1, 1), rule=rule, min_safe_rate=min_safe_rate)
    for iteration, (safe_rate, ret) in enumerate(evaluations):
        with torch.no_grad():
            policy.weight.fill_(iteration)
        evaluation.last = SimpleNamespace(safe_rate=safe_rate, return_mean=ret)
        selection()
    with torch.no_grad():
        policy.weight.fill_(-1.0)
    chosen = selection.restore()
    assert float(policy.weight) == chosen, "the restored weights are those of the chosen iteration"
    return chosen


@pytest.mark.parametrize(
    "evaluations, best",
    [
        ([(1.0, -80.0), (1.0, -70.0), (0.9, -60.0), (1.0, -75.0)], 1),   # the highest J among the safe ones
        ([(0.9, -60.0), (0.95, -90.0), (0.95, -70.0)], 2),               # none safe: the safest, then the higher J
        ([(0.5, -10.0), (1.0, -200.0)], 1),                              # safety first, however good the unsafe J
    ],
)
def test_best_chooses_the_highest_return_among_safe_iterations(evaluations, best):
    assert run_selection("best", evaluations) == best


def test_last_chooses_the_last_iteration_whatever_it_scored():
    assert run_selection("last", [(1.0, -70.0), (0.2, -500.0)]) == 1


def test_imagined_rule_compares_evaluations_in_the_model_and_spends_no_real_episode():
    """The same comparison as best, over ImaginedEvaluationHook results: a known model's imagined s_e and J."""
    from sbrl.control import reference_controller
    from sbrl.envs import KnownModelEnv, make
    from sbrl.evaluation import ImaginedEvaluationHook
    from sbrl.trainers.selection import PolicySelection as Selection

    real = make("sde2d")
    assert run_selection("imagined", [(1.0, -80.0), (1.0, -70.0), (0.9, -60.0)]) == 1
    hook = ImaginedEvaluationHook(KnownModelEnv.from_env(real, seed=0), reference_controller(real), episodes=100, seed=3)
    selection = Selection(hook, nn.Linear(1, 1), nn.Linear(1, 1), rule="imagined")
    out = hook()
    selection()
    assert selection.history == [{"iteration": 0, "safe_rate": out["imagined/safe_rate"], "return_mean": out["imagined/return_mean"]}]
    again = ImaginedEvaluationHook(KnownModelEnv.from_env(real, seed=0), reference_controller(real), episodes=100, seed=3)()
    assert again == out, "an imagined evaluation is reproducible from its seed"
