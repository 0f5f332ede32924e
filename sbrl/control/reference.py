"""The hand-written controller a control engineer would try first on each system, as a TorchRL policy module.

They are the bar a learned policy must clear, and the data source of the model benchmarks. Their
s_e and J over 10,000 real runs are printed by ``python benchmarks/reference_controllers.py``.

* ``sde2d``: the discrete LQR of the linearisation at the origin, Q = diag(1, 1.5), R = 0.03
  (the weight on s2 keeps the stabiliser below Su).
* ``cartpole``: the discrete LQR at the upright pole, Q = diag(0.1, 1, 0.1, 0.1), R = 0.01. It
  balances the pole, but catching the leaning pole drives the cart into Su in most runs: no LQR
  weighting found keeps it safe (the systems spec measured the same). A time-varying LQR around a
  trajectory that lets the pole fall away from Su and swings it back up is safe and balanced
  (``benchmarks/cartpole_safe_swing.py``); it needs the step index, so it is not here.
* ``rocket``: :class:`~sbrl.control.RocketPD`, kp = 8, kd = 6.
* ``quadrotor``: :class:`~sbrl.control.QuadrotorCascadedPD`, flying towards the origin at
  altitude 5.5, over the cylinder.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule

from sbrl.control.linear import LinearFeedback
from sbrl.control.rigid_body import QuadrotorCascadedPD, RocketPD

REFERENCE_CONTROLLERS = {
    "sde2d": ("LQR, Q = diag(1, 1.5), R = 0.03", lambda system: LinearFeedback.lqr(system, [1.0, 1.5], [0.03])),
    "cartpole": ("LQR, Q = diag(0.1, 1, 0.1, 0.1), R = 0.01", lambda system: LinearFeedback.lqr(system, [0.1, 1.0, 0.1, 0.1], [0.01])),
    "rocket": ("position PD, kp = 8, kd = 6", lambda system: RocketPD(system, kp=8.0, kd=6.0)),
    "quadrotor": ("cascaded PD at altitude 5.5", lambda system: QuadrotorCascadedPD(system)),
}


def reference_controller(system, name: str | None = None) -> TensorDictModule:
    """The reference controller of ``system`` (a ``ControlSystem`` or an env over one) as ``observation -> action``.

    ``name`` defaults to the system's own name (``system.name``).

    Example:
        >>> from sbrl.envs import make
        >>> from sbrl.evaluation import evaluate_policy
        >>> env = make("rocket")
        >>> result = evaluate_policy(env, reference_controller(env), episodes=100, seed=0)
        >>> result.safe_rate, round(result.return_mean) > -130
        (1.0, True)
    """
    system = getattr(system, "system", system)
    key = system.name if name is None else name
    if key not in REFERENCE_CONTROLLERS:
        raise ValueError(f"no reference controller for system {key!r}; there is one for {', '.join(REFERENCE_CONTROLLERS)}.")
    module = REFERENCE_CONTROLLERS[key][1](system)
    device = system.action_low.device
    return TensorDictModule(module.to(device), in_keys=["observation"], out_keys=["action"])
