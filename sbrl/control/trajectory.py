"""A planned trajectory and its tracker: direct multiple shooting on a step function, time-varying LQR around the plan."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sbrl._validation import check_last_dim, check_positive_float, check_positive_int
from sbrl.control.linear import discrete_riccati
from sbrl.envs.sde_model_env import KnownModelEnv, SDEModelEnv

StepFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def noise_free_step(model_env: SDEModelEnv) -> StepFn:
    """A model env's step without noise and without the action clip, in float64, differentiable: ``(n, d), (n, m) -> (n, d)``.

    A float64 copy of the model (the known system's own dynamics for a
    :class:`~sbrl.envs.KnownModelEnv`), integrated as the env integrates it (Euler substeps of
    ``dt / substeps``, then the post-step projection); an ensemble without an assignment steps
    with its members' mean drift. The copy is taken now: later fits of the model do not change it.
    The planner keeps the actions within their bounds itself, and a clip's gradient halves where an
    action sits exactly on its bound, as a solver's often do.

    Example:
        >>> from sbrl.envs import make
        >>> known = KnownModelEnv.from_env(make("cartpole"), seed=0)
        >>> state, action = torch.tensor([[0.0, 0.1, 0.0, 0.0]]), torch.tensor([[1.0]])
        >>> step = noise_free_step(known)
        >>> bool(torch.allclose(step(state.double(), action.double()).float(), known.system.step(state, action, noise=False)))
        True
    """
    if not isinstance(model_env, SDEModelEnv):
        raise TypeError(f"model_env must be an SDEModelEnv (or KnownModelEnv), got {type(model_env).__name__}.")
    sde = copy.deepcopy(model_env.sde).double()
    h, substeps = model_env.dt / model_env.substeps, model_env.substeps
    project = sde.system.project if isinstance(model_env, KnownModelEnv) else model_env.project

    def step(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        for _ in range(substeps):
            state = state + h * sde.drift(state, action)
        return state if project is None else project(state)

    return step


def step_jacobians(step: StepFn, states: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Jacobians ``A_t = ds'/ds`` ``(n, d, d)`` and ``B_t = ds'/da`` ``(n, d, m)`` of a batched ``step`` at each row.

    ``step`` must act on each row alone (row ``t`` of its output depends only on row ``t`` of its
    inputs), as a control step does: then one backward pass per state coordinate gives every row's
    Jacobian.

    Example:
        >>> A, B = step_jacobians(lambda s, a: 2 * s + a.sum(-1, keepdim=True), torch.zeros(3, 2), torch.zeros(3, 1))
        >>> A[0].tolist(), B[2].tolist()
        ([[2.0, 0.0], [0.0, 2.0]], [[1.0], [1.0]])
    """
    if states.ndim != 2 or actions.ndim != 2 or states.shape[0] != actions.shape[0]:
        raise ValueError(
            f"states {tuple(states.shape)} and actions {tuple(actions.shape)} must be (n, d) and (n, m) with the same n."
        )
    s = states.detach().clone().requires_grad_(True)
    a = actions.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        out = step(s, a)
        rows = [torch.autograd.grad(out[:, i].sum(), (s, a), retain_graph=i + 1 < out.shape[1], allow_unused=True)
                for i in range(out.shape[1])]
    ds = torch.stack([torch.zeros_like(s) if g is None else g for g, _ in rows], dim=1)
    da = torch.stack([torch.zeros_like(a) if g is None else g for _, g in rows], dim=1)
    return ds, da


def step_equilibrium(step: StepFn, state, action, iterations: int = 50, pull: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """The state-action pair nearest ``(state, action)`` that ``step`` keeps in place: ``step(s*, a*) = s*``, in float64.

    Gauss-Newton on the residual ``step(s, a) - s``, with a pull of weight ``pull`` towards
    ``state`` that picks the nearest of a family of equilibria (a cart at rest is one at every
    position) and keeps the linear solves well posed.

    Example:
        >>> step = lambda s, a: s + 0.1 * (a - s)                   # rests where s = a
        >>> s, a = step_equilibrium(step, torch.tensor([1.0]), torch.tensor([0.0]))
        >>> round(float(s), 3), round(float(a), 3)
        (1.0, 1.0)
    """
    target = torch.as_tensor(state, dtype=torch.float64).reshape(-1)
    s, a = target.clone(), torch.as_tensor(action, dtype=torch.float64).reshape(-1).clone()
    d, m = s.numel(), a.numel()
    eye = torch.eye(d, dtype=torch.float64)
    for _ in range(check_positive_int("iterations", iterations)):
        A, B = (j[0] for j in step_jacobians(step, s[None], a[None]))
        with torch.no_grad():
            residual = torch.cat([step(s[None], a[None])[0] - s, pull * (s - target)])
        jacobian = torch.cat([torch.cat([A - eye, B], 1), torch.cat([pull * eye, torch.zeros(d, m, dtype=torch.float64)], 1)])
        delta = torch.linalg.lstsq(jacobian, -residual[:, None]).solution.squeeze(-1)
        s, a = s + delta[:d], a + delta[d:]
        if float(delta.abs().max()) < 1e-12:
            break
    return s, a


def hold_plan(
    step: StepFn, states, actions, within: float, scale, action_low, action_high, first: bool = False
) -> tuple[torch.Tensor, torch.Tensor, int | None]:
    """The plan with its settled tail replaced by ``step``'s equilibrium where it settles: ``(states, actions, hold_from)``.

    The settle point is the plan's slowest step in its second half (the smallest largest change
    of a coordinate, in units of ``scale``: per coordinate, e.g. S's half-widths); the equilibrium
    ``(s*, a*)`` is :func:`step_equilibrium` from its state and action. ``hold_from`` is the first
    step of the stretch, ending at the settle point, over which every planned state is within
    ``within * scale`` of ``s*`` on every coordinate; from it on the plan is ``s*`` and ``a*``,
    so a finite-horizon plan that drifts off again in its last steps (nothing after its horizon
    asks it to stay) comes back held. Where the settle point is further than that from ``s*`` (the
    plan does not settle) or ``a*`` is out of the bounds, the plan comes back as it is, with
    ``hold_from`` ``None``.

    ``first=True`` holds from the plan's first step within ``within * scale`` of ``s*`` instead:
    a plan that reaches the rest point, leaves it and comes back (a model's artefact: the same
    states ask for two different actions, which a state-only policy cannot imitate) is held from
    its first arrival.

    Example:
        >>> step = lambda s, a: s + 0.1 * a                         # at rest with a = 0
        >>> states = torch.tensor([[1.0], [0.5], [0.0], [0.0], [0.3]])   # settles, then drifts off
        >>> held, acts, k = hold_plan(step, states, torch.tensor([[-5.0], [-5.0], [0.0], [3.0]]), 0.05, [1.0], [-9.0], [9.0])
        >>> k, held.squeeze(-1).tolist(), acts.squeeze(-1).tolist()
        (2, [1.0, 0.5, 0.0, 0.0, 0.0], [-5.0, -5.0, 0.0, 0.0])
        >>> away = torch.tensor([[1.0], [0.0], [0.5], [0.0], [0.0], [0.0]])   # arrives, leaves, comes back
        >>> moves = torch.tensor([[-10.0], [5.0], [-5.0], [0.0], [0.0]])
        >>> [hold_plan(step, away, moves, 0.05, [1.0], [-9.0], [9.0], first=f)[2] for f in (False, True)]
        [3, 1]
    """
    states, actions = torch.as_tensor(states, dtype=torch.float64), torch.as_tensor(actions, dtype=torch.float64)
    within = check_positive_float("within", within)
    scale = torch.as_tensor(scale, dtype=torch.float64).reshape(-1)
    low, high = (torch.as_tensor(v, dtype=torch.float64).reshape(-1) for v in (action_low, action_high))
    T = actions.shape[0]
    motion = ((states[1:] - states[:-1]).abs() / scale).amax(-1)                # (T,)
    settle = T // 2 + int(motion[T // 2 :].argmin())
    s_eq, a_eq = step_equilibrium(step, states[settle], actions[settle])
    near = ((states - s_eq).abs() / scale).amax(-1) <= within                    # (T + 1,)
    if not bool(near[settle]) or not bool(((a_eq >= low) & (a_eq <= high)).all()):
        return states, actions, None
    if first:
        k = int(near.nonzero()[0])
    else:
        k = settle
        while k > 0 and bool(near[k - 1]):
            k -= 1
    states, actions = states.clone(), actions.clone()
    states[k:], actions[k:] = s_eq, a_eq
    return states, actions, k


@dataclass
class PlannedTrajectory:
    """The result of :func:`plan_trajectory`: states ``(T + 1, d)``, actions ``(T, m)`` (float64) and how the solve went.

    ``min_clearance`` is the smallest distance outside the unsafe set along the plan (``-unsafe_margin``).
    """

    states: torch.Tensor
    actions: torch.Tensor
    total_reward: float
    max_defect: float
    min_clearance: float
    iterations: int
    message: str

    @property
    def feasible(self) -> bool:
        """The dynamics hold to 1e-4 along the plan."""
        return self.max_defect < 1e-4


def plan_trajectory(
    step: StepFn,
    start: torch.Tensor,
    horizon: int,
    reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    state_low: torch.Tensor | None = None,
    state_high: torch.Tensor | None = None,
    unsafe_margin: Callable[[torch.Tensor], torch.Tensor] | None = None,
    clearance: float = 0.0,
    guess: tuple[torch.Tensor, torch.Tensor] | None = None,
    maxiter: int = 500,
) -> PlannedTrajectory:
    """The best noise-free trajectory of ``step`` from ``start`` that keeps out of the unsafe set: direct multiple shooting.

    The ``T + 1`` states and ``T`` actions are the variables of one SciPy SLSQP problem: maximise
    ``sum_t reward(s_t, a_t)`` plus the final state's ``reward(s_T, a_{T-1})`` (so that the plan
    ends where the reward is high, not only passes it), subject to ``s_0 = start`` and
    ``s_{t+1} = step(s_t, a_t)`` (equality constraints with their exact Jacobians,
    :func:`step_jacobians`), the actions within ``[action_low, action_high]``, the states within
    ``[state_low, state_high]``, and ``unsafe_margin(s_t) <= -clearance`` for ``t >= 1``
    (``unsafe_margin`` is positive inside the unsafe set, as
    :meth:`~sbrl.envs.SafetySpec.unsafe_margin`). Everything runs in float64; ``step`` must
    accept it. ``guess`` (states, actions) is the start of the solve (default: zero actions, their
    rollout); a solve that stops early still returns its last point, whose ``max_defect`` says how
    far from a trajectory it is.

    Args:
        step: ``(n, d), (n, m) -> (n, d)``, one control step per row, differentiable.
        start: ``(d,)`` the first state.
        horizon: T, the number of steps.
        reward: ``(n, d), (n, m) -> (n,)``.
        action_low, action_high: ``(m,)`` bounds of the actions.
        state_low, state_high: ``(d,)`` bounds of the states (infinite entries: none).
        unsafe_margin: ``(n, d) -> (n,)``, positive inside the unsafe set; ``None``: no constraint.
        clearance: how far outside the unsafe set the plan stays, in the margin's units.
        guess: a starting point ``((T + 1, d), (T, m))``.
        maxiter: SLSQP iterations.

    Example:
        >>> step = lambda s, a: s + 0.1 * a                      # a point moved by its velocity command
        >>> keep_above = lambda s: -0.5 - s[:, 0]                # unsafe below -0.5
        >>> plan = plan_trajectory(step, torch.tensor([1.0]), 20, lambda s, a: -(s[:, 0] + 1).abs(),
        ...                        torch.tensor([-1.0]), torch.tensor([1.0]), unsafe_margin=keep_above, clearance=0.1)
        >>> plan.feasible, round(float(plan.states[:, 0].min()), 3)
        (True, -0.4)
    """
    from scipy.optimize import Bounds, minimize

    T = check_positive_int("horizon", horizon)
    maxiter = check_positive_int("maxiter", maxiter)
    clearance = float(clearance)
    if not np.isfinite(clearance) or clearance < 0:
        raise ValueError(f"clearance={clearance!r} is invalid: expected a finite number >= 0.")
    f64 = torch.float64
    start = torch.as_tensor(start, dtype=f64).reshape(-1)
    d = start.numel()
    low_a, high_a = (torch.as_tensor(v, dtype=f64).reshape(-1) for v in (action_low, action_high))
    m = low_a.numel()
    if not bool(torch.isfinite(start).all()):
        raise ValueError(f"start={start.tolist()} has a non-finite entry; give a finite state.")
    if high_a.numel() != m or not bool((low_a <= high_a).all()):
        raise ValueError(f"action bounds low={low_a.tolist()}, high={high_a.tolist()} must have equal length and low <= high.")
    inf = torch.full((d,), float("inf"), dtype=f64)
    low_s = -inf if state_low is None else torch.as_tensor(state_low, dtype=f64).reshape(-1)
    high_s = inf if state_high is None else torch.as_tensor(state_high, dtype=f64).reshape(-1)
    for name, value in (("state_low", low_s), ("state_high", high_s)):
        check_last_dim(name, value, d)
    n_s = (T + 1) * d

    def unpack(z) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.as_tensor(z, dtype=f64)
        return z[:n_s].reshape(T + 1, d), z[n_s:].reshape(T, m)

    def pack(states, actions) -> np.ndarray:
        return torch.cat([states.reshape(-1), actions.reshape(-1)]).detach().numpy()

    def objective(z):
        states, actions = (v.clone().requires_grad_(True) for v in unpack(z))
        with torch.enable_grad():
            total = reward(states[:-1], actions).sum() + reward(states[-1:], actions[-1:]).sum()
            grads = torch.autograd.grad(-total, (states, actions), allow_unused=True)
        grads = [torch.zeros_like(v) if g is None else g for v, g in zip((states, actions), grads)]
        return -float(total.detach()), np.nan_to_num(pack(*grads))

    def defects(z):
        states, actions = unpack(z)
        with torch.no_grad():
            return torch.cat([states[0] - start, (states[1:] - step(states[:-1], actions)).reshape(-1)]).numpy()

    t_idx, i_idx, j_idx = np.arange(T)[:, None, None], np.arange(d)[None, :, None], np.arange(d)[None, None, :]
    k_idx = np.arange(m)[None, None, :]

    def defects_jacobian(z):
        states, actions = unpack(z)
        ds, da = step_jacobians(step, states[:-1], actions)
        jac = np.zeros((n_s, z.size))
        jac[:d, :d] = np.eye(d)
        rows = d + d * t_idx + i_idx
        jac[rows, d * (t_idx + 1) + j_idx] = np.broadcast_to(np.eye(d), (T, d, d))
        jac[rows, d * t_idx + j_idx] = -ds.numpy()
        jac[rows, n_s + m * t_idx + k_idx] = -da.numpy()
        return jac

    constraints = [{"type": "eq", "fun": defects, "jac": defects_jacobian}]
    if unsafe_margin is not None:
        def clearances(z):
            with torch.no_grad():
                return (-unsafe_margin(unpack(z)[0][1:]) - clearance).numpy()

        def clearances_jacobian(z):
            states = unpack(z)[0].clone().requires_grad_(True)
            with torch.enable_grad():
                (grad,) = torch.autograd.grad(unsafe_margin(states[1:]).sum(), states)
            jac = np.zeros((T, z.size))
            jac[np.arange(T)[:, None], d * (np.arange(T)[:, None] + 1) + np.arange(d)[None, :]] = -grad[1:].numpy()
            return jac

        constraints.append({"type": "ineq", "fun": clearances, "jac": clearances_jacobian})

    if guess is None:
        actions = torch.zeros(T, m, dtype=f64).clamp(low_a, high_a)
        states = [start]
        with torch.no_grad():
            for k in range(T):
                states.append(step(states[-1].unsqueeze(0), actions[k : k + 1]).squeeze(0))
        guess = (torch.stack(states), actions)
    guess_states, guess_actions = (torch.as_tensor(v, dtype=f64) for v in guess)
    if tuple(guess_states.shape) != (T + 1, d) or tuple(guess_actions.shape) != (T, m):
        raise ValueError(
            f"guess has shapes {tuple(guess_states.shape)} and {tuple(guess_actions.shape)}; expected {(T + 1, d)} and {(T, m)}."
        )
    # the start is pinned by its defect, not bounded; infinite entries are no bound
    lo = pack(torch.cat([-inf.unsqueeze(0), low_s.expand(T, d)]), low_a.expand(T, m))
    hi = pack(torch.cat([inf.unsqueeze(0), high_s.expand(T, d)]), high_a.expand(T, m))
    z0 = np.clip(pack(guess_states, guess_actions), lo, hi)
    result = minimize(objective, z0, jac=True, method="SLSQP", bounds=Bounds(lo, hi), constraints=constraints,
                      options={"maxiter": maxiter, "ftol": 1e-6})
    states, actions = unpack(result.x)
    with torch.no_grad():
        total = float(reward(states[:-1], actions).sum())
        min_clearance = float("inf") if unsafe_margin is None else float((-unsafe_margin(states[1:])).min())
    return PlannedTrajectory(states.clone(), actions.clone(), total, float(np.abs(defects(result.x)).max()), min_clearance,
                             int(result.nit), str(result.message))


class TrajectoryTracker(nn.Module):
    """Time-varying LQR around a planned trajectory: ``a = clamp(U_t - K_t (s - S_t), low, high)``.

    The gains come from a backward Riccati recursion over the linearisations of ``step`` along
    ``(S, U)`` (:func:`step_jacobians`), with per-step costs ``(s - S_t)' Q (s - S_t) + (a - U_t)' R (a - U_t)``
    and ``10 Q`` at the end. With ``hold_from`` the plan rests at an equilibrium from that step on
    (:func:`hold_plan`): there the gain is the stationary LQR's of the linearisation at it
    (:func:`~sbrl.control.discrete_riccati`), whose cost-to-go ends the recursion before it,
    so that the tracker stabilises the rest point as a time-invariant law, without the end's
    effects. :meth:`act` is the controller at a given step; as a module (for
    rollouts) its step index is the number of calls since :meth:`restart`, one call per step of a
    batched rollout, and past the plan's end it keeps the last gain.

    Args:
        step: the step the plan was made with.
        states, actions: the plan, ``(T + 1, d)`` and ``(T, m)``.
        state_weights: ``(d,)`` the diagonal of Q.
        action_weights: ``(m,)`` the diagonal of R.
        action_low, action_high: ``(m,)`` the action bounds.
        hold_from: the step from which the plan rests at an equilibrium (``None``: it does not).

    Example:
        >>> step = lambda s, a: s + 0.1 * a
        >>> plan = (torch.zeros(11, 1), torch.zeros(10, 1))
        >>> tracker = TrajectoryTracker(step, *plan, [1.0], [0.1], [-1.0], [1.0])
        >>> float(tracker.act(0, torch.tensor([[0.5]]))) < 0                 # pushes back towards the plan
        True
        >>> held = TrajectoryTracker(step, *plan, [1.0], [0.1], [-1.0], [1.0], hold_from=4)
        >>> bool(torch.allclose(held.gains[4:], held.gains[9])), held.hold_from
        (True, 4)
    """

    def __init__(self, step: StepFn, states, actions, state_weights, action_weights, action_low, action_high, hold_from: int | None = None):
        super().__init__()
        f64 = torch.float64
        states, actions = torch.as_tensor(states, dtype=f64), torch.as_tensor(actions, dtype=f64)
        if states.ndim != 2 or actions.ndim != 2 or states.shape[0] != actions.shape[0] + 1:
            raise ValueError(f"the plan's states {tuple(states.shape)} and actions {tuple(actions.shape)} must be (T + 1, d) and (T, m).")
        q = torch.diag(torch.as_tensor(state_weights, dtype=f64).reshape(-1))
        r = torch.diag(torch.as_tensor(action_weights, dtype=f64).reshape(-1))
        check_last_dim("state_weights", q.diagonal(), states.shape[1])
        check_last_dim("action_weights", r.diagonal(), actions.shape[1])
        if not bool((q.diagonal() >= 0).all()) or not bool((r.diagonal() > 0).all()):
            raise ValueError(f"state_weights must be >= 0 and action_weights > 0, got {q.diagonal().tolist()} and {r.diagonal().tolist()}.")
        T = actions.shape[0]
        if hold_from is not None and not (isinstance(hold_from, int) and 0 <= hold_from < T):
            raise ValueError(f"hold_from={hold_from!r} is invalid: expected a step in [0, {T}) of the plan, or None.")
        a, b = step_jacobians(step, states[:-1], actions)
        p, gains, end, held = 10 * q, [], T, []
        if hold_from is not None:  # the rest point's stationary LQR, and its cost-to-go where the recursion starts
            gain, p = discrete_riccati(a[hold_from], b[hold_from], q, r)
            end, held = hold_from, [gain] * (T - hold_from)
        for k in reversed(range(end)):
            gain = torch.linalg.solve(r + b[k].T @ p @ b[k], b[k].T @ p @ a[k])
            p = q + a[k].T @ p @ (a[k] - b[k] @ gain)
            p = 0.5 * (p + p.T)
            gains.append(gain)
        self.register_buffer("gains", torch.stack(gains[::-1] + held).float())
        self.register_buffer("hold_step", torch.tensor(-1 if hold_from is None else hold_from))
        self.register_buffer("states", states.float())
        self.register_buffer("actions", actions.float())
        self.register_buffer("low", torch.as_tensor(action_low, dtype=torch.float32).reshape(-1))
        self.register_buffer("high", torch.as_tensor(action_high, dtype=torch.float32).reshape(-1))
        self.t = 0

    @classmethod
    def from_buffers(cls, buffers: dict) -> "TrajectoryTracker":
        """A tracker from another's ``state_dict()`` (its plan, gains and bounds), without solving the LQR again (a checkpoint's)."""
        missing = {"gains", "states", "actions", "low", "high"} - set(buffers)
        if missing:
            raise KeyError(f"the tracker's buffers lack {sorted(missing)}; give a TrajectoryTracker's state_dict().")
        tracker = cls.__new__(cls)
        nn.Module.__init__(tracker)
        for name in ("gains", "states", "actions", "low", "high"):
            tracker.register_buffer(name, torch.as_tensor(buffers[name]).float().clone())
        tracker.register_buffer("hold_step", torch.as_tensor(buffers.get("hold_step", -1)).long().clone())
        tracker.t = 0
        return tracker

    @property
    def hold_from(self) -> int | None:
        """The step from which the plan rests at an equilibrium, held by the stationary gain (``None``: no hold)."""
        step = int(self.hold_step)
        return None if step < 0 else step

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    def restart(self) -> None:
        """Start counting steps again (the next call acts at step 0)."""
        self.t = 0

    def act(self, t, state: torch.Tensor) -> torch.Tensor:
        """The tracker's action at step ``t`` (one for the batch, or one per state, as in :meth:`unclamped`) for states ``(*batch, d)``."""
        return self.unclamped(t, state).clamp(self.low, self.high)

    def unclamped(self, t, state: torch.Tensor) -> torch.Tensor:
        """``U_t - K_t (s - S_t)`` before the clip: outside the bounds, the state is beyond the tracker's linear regime.

        ``t`` is one step for the whole batch (an int), or a step per state (an integer tensor of
        the batch's shape, e.g. a collector's ``step_count``); steps beyond the plan use its last.
        """
        if isinstance(t, torch.Tensor) and t.numel() > 1:
            if t.shape != state.shape[:-1]:
                raise ValueError(f"t has shape {tuple(t.shape)}; expected one step per state, {tuple(state.shape[:-1])}.")
            k = t.long().clamp(0, self.horizon - 1)
            error = (state - self.states[k]).unsqueeze(-1)
            return self.actions[k] - (self.gains[k] @ error).squeeze(-1)
        k = min(max(int(t), 0), self.horizon - 1)
        return self.actions[k] - (state - self.states[k]) @ self.gains[k].T

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action = self.act(self.t, observation)
        self.t += 1
        return action

