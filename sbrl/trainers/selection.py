"""The rule, fixed in the config, that picks the reported policy among a run's evaluated ones."""

from __future__ import annotations

import copy

from torchrl.trainers import TrainerHookBase

from sbrl._validation import check_fraction

SELECTION_RULES = ("last", "best", "imagined", "imagined_last_model")


class PolicySelection(TrainerHookBase):
    """Keep the policy (and barrier) that a fixed rule selects from the training-time evaluations.

    * ``"last"``: the policy after the last iteration.
    * ``"best"``: among evaluations with ``safe_rate >= min_safe_rate`` the one with the highest
      mean return; if none reaches it, the highest safe rate (ties: the higher return).
    * ``"imagined"``: the same comparison over evaluations in the model
      (:class:`~sbrl.evaluation.ImaginedEvaluationHook`: imagined s_e and J), so the choice spends
      no real episode; ``evaluation`` is then that hook. The comparison itself is the same code.
    * ``"imagined_last_model"``: as ``"imagined"`` while training, and every evaluated
      iteration's weights are kept; :meth:`rescore` then measures them all again under the model
      as it is at the end (fitted on all the data) with one seed for all, and takes the best by the
      same comparison. Under ``"imagined"`` each iteration is scored by its own iteration's model,
      and the first one, fitted on one batch, is the least reliable.

    Registered at ``"post_steps_log"`` after a :class:`~sbrl.evaluation.SafetyEvaluationHook`,
    whose ``last`` evaluation it reads whenever that hook evaluated in the same iteration. The
    training-time evaluations only choose; the reported numbers are measured afterwards on fresh
    evaluation seeds, so the choice does not inflate them. Its ``state_dict`` carries the chosen
    weights, so a resumed run keeps its choice.

    Args:
        evaluation (SafetyEvaluationHook or ImaginedEvaluationHook): the hook whose evaluations are
            compared (anything with a ``last`` result carrying ``safe_rate`` and ``return_mean``).
        policy, barrier: the trained networks (copied when selected).
        rule (str): ``"last"``, ``"best"`` or ``"imagined"``.
        min_safe_rate (float in [0, 1]): the safe rate a ``"best"`` candidate must reach.

    Example:
        >>> from types import SimpleNamespace
        >>> from torch import nn
        >>> evaluation = SimpleNamespace(last=SimpleNamespace(safe_rate=1.0, return_mean=-70.0))
        >>> selection = PolicySelection(evaluation, nn.Linear(2, 1), nn.Linear(2, 1), rule="best")
        >>> selection()
        {'selected_iteration': 0.0}
        >>> selection.iteration, selection.score
        (0, (1, -70.0))
    """

    def __init__(self, evaluation, policy, barrier, rule: str = "last", min_safe_rate: float = 0.999):
        if rule not in SELECTION_RULES:
            raise ValueError(f"selection rule {rule!r} is unknown; choose one of {SELECTION_RULES}.")
        self.evaluation = evaluation
        self.policy, self.barrier = policy, barrier
        self.rule = rule
        self.min_safe_rate = check_fraction("min_safe_rate", min_safe_rate, low_open=False)
        self.calls = 0
        self._seen = None  # the evaluation result last compared (each evaluation is a new object)
        self.iteration: int | None = None
        self.score: tuple | None = None
        self.policy_state: dict | None = None
        self.barrier_state: dict | None = None
        self.history: list[dict] = []  # every evaluation compared: iteration, safe_rate, return_mean
        self.candidates: list[dict] = []  # imagined_last_model: every evaluated iteration's weights
        self.rescored: list[dict] = []  # imagined_last_model: the same comparison under the last model

    def _score(self, result) -> tuple:
        if result.safe_rate >= self.min_safe_rate:
            return (1, float(result.return_mean))
        return (0, float(result.safe_rate), float(result.return_mean))

    def __call__(self, batch=None) -> dict | None:
        iteration, self.calls = self.calls, self.calls + 1
        evaluated = self.evaluation.last is not None and self.evaluation.last is not self._seen
        self._seen = self.evaluation.last
        if evaluated:
            last = self.evaluation.last
            self.history.append({"iteration": iteration, "safe_rate": float(last.safe_rate), "return_mean": float(last.return_mean)})
            if self.rule == "imagined_last_model":
                self.candidates.append({
                    "iteration": iteration, "policy": copy.deepcopy(self.policy.state_dict()),
                    "barrier": copy.deepcopy(self.barrier.state_dict()),
                })
        if self.rule == "last":
            take = True
        elif not evaluated:
            return None
        else:
            score = self._score(self.evaluation.last)
            take = self.score is None or score > self.score
            if take:
                self.score = score
        if take:
            self.iteration = iteration
            self.policy_state = copy.deepcopy(self.policy.state_dict())
            self.barrier_state = copy.deepcopy(self.barrier.state_dict())
        return {"selected_iteration": float(self.iteration)}

    def rescore(self, seed: int) -> None:
        """``imagined_last_model``: measure every kept iteration's policy with ``evaluation.measure(seed)`` and select again.

        ``evaluation`` (an :class:`~sbrl.evaluation.ImaginedEvaluationHook`) measures with the model
        as it is now, and the same ``seed`` for every candidate (the same start states and noise).
        The comparison is :meth:`__call__`'s; the scores are kept in ``rescored``. The policy's
        weights are those of the new choice afterwards.
        """
        if self.rule != "imagined_last_model":
            raise RuntimeError(f"rescore is for the imagined_last_model rule; this selection's rule is {self.rule!r}.")
        if not self.candidates:
            raise RuntimeError("no iteration was evaluated yet: nothing to rescore.")
        self.rescored, best = [], None
        for candidate in self.candidates:
            self.policy.load_state_dict(candidate["policy"])
            self.evaluation.measure(seed)
            result = self.evaluation.last
            self.rescored.append({"iteration": candidate["iteration"], "safe_rate": float(result.safe_rate), "return_mean": float(result.return_mean)})
            score = self._score(result)
            if best is None or score > best[0]:
                best = (score, candidate)
        self.score, chosen = best
        self.iteration = chosen["iteration"]
        self.policy_state, self.barrier_state = chosen["policy"], chosen["barrier"]
        self.policy.load_state_dict(self.policy_state)

    def restore(self) -> int:
        """Load the selected weights into the policy and barrier; returns the selected iteration."""
        if self.policy_state is None:
            raise RuntimeError("no policy was selected yet: the run has not finished an iteration.")
        self.policy.load_state_dict(self.policy_state)
        self.barrier.load_state_dict(self.barrier_state)
        return int(self.iteration)

    def register(self, trainer, name: str = "policy_selection") -> None:
        trainer.register_module(name, self)
        trainer.register_op("post_steps_log", self)

    def state_dict(self) -> dict:
        return {
            "calls": self.calls, "iteration": self.iteration,
            "score": list(self.score) if self.score is not None else None,
            "policy": self.policy_state, "barrier": self.barrier_state, "history": list(self.history),
            "candidates": list(self.candidates), "rescored": list(self.rescored),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        self.calls = int(state_dict["calls"])
        self.iteration = state_dict["iteration"]
        self.score = tuple(state_dict["score"]) if state_dict["score"] is not None else None
        self.policy_state, self.barrier_state = state_dict["policy"], state_dict["barrier"]
        self.history = [dict(h) for h in state_dict["history"]]
        self.candidates = [dict(c) for c in state_dict.get("candidates", [])]
        self.rescored = [dict(r) for r in state_dict.get("rescored", [])]
