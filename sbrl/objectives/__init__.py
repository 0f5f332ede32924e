"""TorchRL loss modules of sbrl."""

from sbrl.objectives.sde_model_loss import SDEModelLoss

__all__ = ["SDEModelLoss"]
