"""Hand-written controllers: linear feedback and LQR, the rigid bodies' PD controllers, each system's reference controller, and a planned trajectory with its tracker."""

from sbrl.control.features import BodyFrameFeatures
from sbrl.control.linear import LinearFeedback, discrete_lqr, discrete_riccati, linearize
from sbrl.control.reference import REFERENCE_CONTROLLERS, reference_controller
from sbrl.control.rigid_body import QuadrotorCascadedPD, RocketPD
from sbrl.control.trajectory import PlannedTrajectory, TrajectoryTracker, noise_free_step, plan_trajectory

__all__ = [
    "BodyFrameFeatures", "LinearFeedback", "PlannedTrajectory", "QuadrotorCascadedPD", "REFERENCE_CONTROLLERS", "RocketPD", "TrajectoryTracker",
    "discrete_lqr", "discrete_riccati", "linearize", "noise_free_step", "plan_trajectory", "reference_controller",
]
