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


class LastModelVerdict:
    """An imagined evaluation whose ``measure`` reads the policy's weight (its iteration) and looks up the last model's verdict."""

    def __init__(self, verdicts):
        self.verdicts, self.seeds, self.last = verdicts, [], None

    def measure(self, seed):
        self.seeds.append(seed)
        safe_rate, ret = self.verdicts[int(self.policy.weight)]
        self.last = SimpleNamespace(safe_rate=safe_rate, return_mean=ret)


def test_imagined_last_model_scores_every_iteration_again_under_the_last_model():
    """Each iteration's own model liked iteration 0; the last model sees it unsafe and prefers iteration 2."""
    evaluation = LastModelVerdict({0: (0.5, -60.0), 1: (1.0, -80.0), 2: (1.0, -75.0)})
    policy = nn.Linear(1, 1)
    evaluation.policy = policy
    selection = PolicySelection(evaluation, policy, nn.Linear(1, 1), rule="imagined_last_model")
    for iteration, (safe_rate, ret) in enumerate([(1.0, -60.0), (1.0, -90.0), (0.9, -70.0)]):
        with torch.no_grad():
            policy.weight.fill_(iteration)
        evaluation.last = SimpleNamespace(safe_rate=safe_rate, return_mean=ret)
        selection()
    assert selection.iteration == 0, "while training it compares as the imagined rule"
    resumed = PolicySelection(evaluation, policy, nn.Linear(1, 1), rule="imagined_last_model")
    resumed.load_state_dict(selection.state_dict())          # a resumed run keeps the candidates
    resumed.rescore(seed=7)
    assert evaluation.seeds == [7, 7, 7], "one seed for every candidate"
    assert [r["safe_rate"] for r in resumed.rescored] == [0.5, 1.0, 1.0]
    with torch.no_grad():
        policy.weight.fill_(-1.0)
    assert resumed.restore() == 2 and float(policy.weight) == 2.0
    with pytest.raises(RuntimeError, match="imagined_last_model"):
        PolicySelection(evaluation, policy, nn.Linear(1, 1), rule="imagined").rescore(seed=0)
