"""Hand-written controllers: linear feedback and LQR, the rigid bodies' PD controllers, and each system's reference controller."""

from sbrl.control.features import BodyFrameFeatures
from sbrl.control.linear import LinearFeedback, discrete_lqr, linearize
from sbrl.control.reference import REFERENCE_CONTROLLERS, reference_controller
from sbrl.control.rigid_body import QuadrotorCascadedPD, RocketPD

__all__ = ["BodyFrameFeatures", "LinearFeedback", "QuadrotorCascadedPD", "REFERENCE_CONTROLLERS", "RocketPD", "discrete_lqr", "linearize", "reference_controller"]
