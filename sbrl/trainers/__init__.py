"""The training machinery, mirroring ``torchrl.trainers``: phases, steppers, trainer hooks and the algorithms.

* :mod:`~sbrl.trainers.common`: named seed streams, the divergence guard, the guarded step;
* :mod:`~sbrl.trainers.model_phase`, :mod:`~sbrl.trainers.barrier_phase`,
  :mod:`~sbrl.trainers.policy_phase`: the three learning phases of an outer iteration;
* :mod:`~sbrl.trainers.soft_barrier_stepper`, :mod:`~sbrl.trainers.cmdp_stepper`: one iteration of
  the method and of the baselines as TorchRL ``OptimizationStepper``\\ s;
* :mod:`~sbrl.trainers.replay`, :mod:`~sbrl.trainers.selection`, :mod:`~sbrl.trainers.checkpointing`,
  :mod:`~sbrl.trainers.accounting`: trainer hooks; :mod:`~sbrl.trainers.trainer_state`: what is read of the ``Trainer`` beyond its API;
* :mod:`sbrl.trainers.algorithms`: the builders of ``sbrl-train`` (imported on their own).
"""

from sbrl.trainers.accounting import PhaseClock, TrainingSafetyHook
from sbrl.trainers.barrier_phase import fit_barrier, imagined_states, visited_state_sampler
from sbrl.trainers.checkpointing import CheckpointHook, load_checkpoint, save_atomic
from sbrl.trainers.cmdp_stepper import CMDPStepper, Constraint, PPOSizes
from sbrl.trainers.common import DivergenceGuard, SeedStream, TrainingDivergedError, derived_seed, guarded_step
from sbrl.trainers.model_phase import collect_transitions, fit_model
from sbrl.trainers.policy_phase import fit_policy
from sbrl.trainers.replay import AccumulatingReplay
from sbrl.trainers.selection import SELECTION_RULES, PolicySelection
from sbrl.trainers.soft_barrier_stepper import PhaseSizes, SoftBarrierStepper

__all__ = [
    "AccumulatingReplay", "CMDPStepper", "PhaseClock", "TrainingSafetyHook", "CheckpointHook", "Constraint", "DivergenceGuard", "PPOSizes", "PhaseSizes",
    "PolicySelection", "SELECTION_RULES", "SeedStream", "SoftBarrierStepper", "TrainingDivergedError", "collect_transitions",
    "derived_seed", "fit_barrier", "fit_model", "fit_policy", "guarded_step", "imagined_states", "load_checkpoint",
    "save_atomic", "visited_state_sampler",
]
