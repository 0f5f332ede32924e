"""The replay buffer of real transitions as a TorchRL trainer hook that accumulates and checkpoints."""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.trainers import TrainerHookBase

from sbrl._validation import check_positive_int


class AccumulatingReplay(TrainerHookBase):
    """Extend a replay buffer with every collected batch (flattened), never replacing or overwriting it.

    Registered at ``"batch_process"`` (like TorchRL's ``ReplayBufferTrainer.extend``) and as a
    trainer module: its ``state_dict`` is the buffer's content as plain tensors, so a checkpoint
    loaded with ``weights_only=True`` restores the buffer exactly.

    Args:
        capacity (int): the most transitions it holds; a batch that would not fit raises ``ValueError``.
        device: where the buffer stores them. Default ``"cpu"``.

    Example:
        >>> import torch
        >>> replay = AccumulatingReplay(capacity=100)
        >>> _ = replay(TensorDict({"observation": torch.zeros(4, 5, 2)}, [4, 5]))
        >>> len(replay.buffer), len(AccumulatingReplay.from_state(replay.state_dict(), 100).buffer)
        (20, 20)
    """

    def __init__(self, capacity: int, device="cpu"):
        self.capacity = check_positive_int("capacity", capacity)
        self.device = device
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(self.capacity, device=device))

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if len(self.buffer) + batch.numel() > self.capacity:
            raise ValueError(
                f"the replay buffer holds {len(self.buffer)} of at most {self.capacity} transitions and cannot take "
                f"{batch.numel()} more; raise its capacity (replay_capacity) to the run's total real steps."
            )
        self.buffer.extend(batch.reshape(-1).to(self.device))
        return batch

    def register(self, trainer, name: str = "replay") -> None:
        trainer.register_module(name, self)
        trainer.register_op("batch_process", self)

    def state_dict(self) -> dict:
        n = len(self.buffer)
        return {"size": n, "data": self.buffer[:].to_dict() if n else {}}

    def load_state_dict(self, state_dict: dict) -> None:
        self.buffer.empty()
        n = int(state_dict["size"])
        if n:
            self.buffer.extend(TensorDict(state_dict["data"], batch_size=[n], device=self.device))

    @classmethod
    def from_state(cls, state_dict: dict, capacity: int, device="cpu") -> "AccumulatingReplay":
        replay = cls(capacity, device)
        replay.load_state_dict(state_dict)
        return replay
