"""The algorithms of ``sbrl-train``, each a builder of a stock TorchRL trainer (like ``torchrl.trainers.algorithms``).

An algorithm has ``iterations(cfg) -> (config path, count)``, ``check(cfg)`` (its own config
section, before anything is built) and ``build(cfg, run_dir, done_frames, extra) -> TrainingRun``.
"""

from sbrl.trainers.algorithms.cmdp import CMDPAlgorithm
from sbrl.trainers.algorithms.common import TrainingRun
from sbrl.trainers.algorithms.reference import ReferenceAlgorithm
from sbrl.trainers.algorithms.soft_barrier import SoftBarrierAlgorithm, SoftBarrierRun

ALGORITHMS: dict = {"soft_barrier": SoftBarrierAlgorithm, "ppo_lag": CMDPAlgorithm, "focops": CMDPAlgorithm, "ppo": CMDPAlgorithm, "reference": ReferenceAlgorithm}

__all__ = ["ALGORITHMS", "CMDPAlgorithm", "ReferenceAlgorithm", "SoftBarrierAlgorithm", "SoftBarrierRun", "TrainingRun"]
