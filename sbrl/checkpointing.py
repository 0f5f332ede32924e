"""Atomic, weights-only checkpoints of a TorchRL trainer and the hook that writes them."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torchrl.trainers import TrainerHookBase


def save_atomic(state: dict, path: str | os.PathLike) -> Path:
    """``torch.save(state)`` to a temporary file beside ``path``, then rename it over ``path``.

    A run killed while saving leaves the previous checkpoint intact.

    Example:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> path = save_atomic({"step": torch.tensor(3)}, Path(folder) / "last.pt")
        >>> int(load_checkpoint(path)["step"]), sorted(p.name for p in path.parent.iterdir())
        (3, ['last.pt'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a checkpoint written by :func:`save_atomic` with ``weights_only=True`` (no pickled code)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {str(path)!r}.")
    return torch.load(path, map_location="cpu", weights_only=True)


def trainer_state(trainer) -> dict:
    """The state of a TorchRL ``Trainer`` a resumed run needs: counters, log history and registered modules."""
    return {
        "collected_frames": int(trainer.collected_frames),
        "optim_count": int(trainer._optim_count),
        "last_log": dict(trainer._last_log),
        "log_history": {k: [float(v) for v in vs] for k, vs in trainer._log_dict.items()},
        "modules": {name: module.state_dict() for name, module in trainer._modules.items()},
    }


def load_trainer_state(trainer, state: dict) -> None:
    """Restore what :func:`trainer_state` saved into a freshly built trainer with the same modules."""
    missing = sorted(set(trainer._modules) - set(state["modules"]))
    if missing:
        raise KeyError(f"the checkpoint has no state for the trainer modules {missing}; it was written by another configuration.")
    trainer.collected_frames = state["collected_frames"]
    trainer._optim_count = state["optim_count"]
    trainer._last_log = dict(state["last_log"])
    trainer._log_dict.clear()
    trainer._log_dict.update({k: list(v) for k, v in state["log_history"].items()})
    for name, module in trainer._modules.items():
        module.load_state_dict(state["modules"][name])


class CheckpointHook(TrainerHookBase):
    """Write the trainer's state atomically after every ``interval``-th outer iteration.

    Registered at ``"post_steps_log"`` after the evaluation hooks (so their state is included). The
    file holds :func:`trainer_state` (networks, optimisers, multipliers and buffers of the
    registered modules, the replay buffer, counters, log history), the global RNG state and
    ``extra()`` (for example the accumulated wall time); it is loaded with ``weights_only=True``.

    Args:
        path: the checkpoint file.
        interval (int): save every ``interval`` iterations. Default 1.
        extra (callable, optional): returns a dict of plain values stored under ``"extra"``.
    """

    def __init__(self, path: str | os.PathLike, interval: int = 1, extra=None):
        self.path = Path(path)
        self.interval = int(interval)
        self.extra = extra
        self.count = 0
        self.trainer = None

    def __call__(self, batch=None) -> None:
        self.count += 1
        if self.count % self.interval == 0:
            self.save()

    def save(self) -> Path:
        state = {
            "trainer": trainer_state(self.trainer),
            "rng": {"torch": torch.get_rng_state()},
            "extra": self.extra() if self.extra is not None else {},
        }
        return save_atomic(state, self.path)

    def register(self, trainer, name: str = "checkpoint") -> None:
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)

    def state_dict(self) -> dict:
        return {"count": self.count}

    def load_state_dict(self, state_dict: dict) -> None:
        self.count = int(state_dict["count"])
