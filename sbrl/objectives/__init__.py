"""TorchRL loss modules of sbrl."""

from sbrl.objectives.barrier_loss import BarrierLoss
from sbrl.objectives.focops import FOCOPSLoss
from sbrl.objectives.policy_loss import SoftBarrierPolicyLoss, smooth_max
from sbrl.objectives.ppo_lagrangian import PPOLagrangianLoss
from sbrl.objectives.sde_model_loss import SDEModelLoss
from sbrl.objectives.value_loss import ImaginedValueLoss, lambda_returns

__all__ = [
    "BarrierLoss", "FOCOPSLoss", "ImaginedValueLoss", "PPOLagrangianLoss", "SDEModelLoss", "SoftBarrierPolicyLoss",
    "lambda_returns", "smooth_max",
]
