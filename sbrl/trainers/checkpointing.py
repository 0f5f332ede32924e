"""Atomic, weights-only checkpoints of a TorchRL trainer and the hook that writes them."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torchrl.trainers import TrainerHookBase

from sbrl.trainers.trainer_state import trainer_state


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
