"""What a run spends: real episodes that entered Su while it learned, and wall time by phase, as trainer hooks."""

from __future__ import annotations

import time

from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase


def unsafe_episodes(batch: TensorDictBase):
    """Which episodes of a batch of whole episodes (shape ``(envs, T)``, or one episode ``(T,)``) entered Su: a cost above 0 at any step.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cost = torch.zeros(3, 5, 1); cost[2, 4] = 1.0
        >>> unsafe_episodes(TensorDict({("next", "cost"): cost}, [3, 5]))
        tensor([False, False,  True])
    """
    cost = batch.get(("next", "cost"))
    return cost.reshape(*batch.shape[:-1], -1).amax(-1) > 0 if batch.ndim > 1 else cost.amax() > 0


class TrainingSafetyHook(TrainerHookBase):
    """Count the collected real episodes that entered Su: the safety of the run while it learns.

    Registered at ``"batch_process"`` (it reads each collected batch of whole episodes, shape
    ``(envs, T)``, and returns it unchanged) and at ``"post_steps_log"`` (it logs
    ``train/unsafe_episodes`` of the last batch). ``history`` holds, per batch, the real env steps
    collected so far, the episodes and the unsafe ones; it is the hook's ``state_dict``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> hook = TrainingSafetyHook()
        >>> cost = torch.zeros(4, 10, 1); cost[1, 7] = 1.0
        >>> _ = hook(TensorDict({("next", "cost"): cost}, [4, 10]))
        >>> hook.history, hook.log()
        ([{'real_env_steps': 40, 'episodes': 4, 'unsafe_episodes': 1}], {'train/unsafe_episodes': 1.0})
    """

    def __init__(self):
        self.history: list[dict] = []

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        unsafe = unsafe_episodes(batch)
        steps = (self.history[-1]["real_env_steps"] if self.history else 0) + batch.numel()
        self.history.append({"real_env_steps": int(steps), "episodes": int(unsafe.numel()), "unsafe_episodes": int(unsafe.sum())})
        return batch

    def log(self, batch=None) -> dict | None:
        return {"train/unsafe_episodes": float(self.history[-1]["unsafe_episodes"])} if self.history else None

    @property
    def totals(self) -> dict:
        """Episodes collected and unsafe ones over the whole run."""
        return {"episodes": sum(h["episodes"] for h in self.history), "unsafe_episodes": sum(h["unsafe_episodes"] for h in self.history)}

    def register(self, trainer, name: str = "training_safety") -> None:
        trainer.register_module(name, self)
        trainer.register_op("batch_process", self)
        trainer.register_op("post_steps_log", self.log)

    def state_dict(self) -> dict:
        return {"history": [dict(h) for h in self.history]}

    def load_state_dict(self, state_dict: dict) -> None:
        self.history = [dict(h) for h in state_dict["history"]]


class PhaseClock(TrainerHookBase):
    """Wall seconds of collection, and of named phases that others add with :meth:`add`, summed over the run.

    Register it before every other ``batch_process`` hook and after every other ``post_steps_log``
    hook: the time from the end of one iteration's logging to the next batch is the collection's.
    Its ``state_dict`` carries the sums, so a resumed run adds to them.

    Example:
        >>> clock = PhaseClock()
        >>> clock.add("model", 1.5); clock.add("model", 0.5)
        >>> clock.seconds
        {'collection': 0.0, 'model': 2.0}
    """

    def __init__(self):
        self.seconds: dict[str, float] = {"collection": 0.0}
        self._mark = time.perf_counter()

    def add(self, phase: str, seconds: float) -> None:
        self.seconds[phase] = self.seconds.get(phase, 0.0) + float(seconds)

    def timed(self, phase: str, fn, *args, **kwargs):
        """Call ``fn(*args, **kwargs)`` and add its wall time to ``phase``."""
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.add(phase, time.perf_counter() - start)

    def collected(self, batch: TensorDictBase) -> TensorDictBase:
        self.add("collection", time.perf_counter() - self._mark)
        return batch

    def logged(self, batch=None) -> None:
        self._mark = time.perf_counter()

    def register(self, trainer, name: str = "phase_clock") -> None:
        trainer.register_module(name, self)
        trainer.register_op("batch_process", self.collected)

    def register_last(self, trainer) -> None:
        """Register the end-of-iteration mark (after the other ``post_steps_log`` hooks)."""
        trainer.register_op("post_steps_log", self.logged)

    def state_dict(self) -> dict:
        return {"seconds": dict(self.seconds)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.seconds = {k: float(v) for k, v in state_dict["seconds"].items()}
        self._mark = time.perf_counter()
