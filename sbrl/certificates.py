"""Certificates beyond sampled states: a data-only bound with a model-error term, and a Lipschitz grid check on 2-D systems.

Two additions to the evaluator's bounds (:func:`~sbrl.evaluation.practical_lower_bound`), each with
what it assumes:

* :func:`data_only_bound`: Kushner's c-martingale bound ``1 - (eta + T (c + eps)) / lam_u`` in which
  ``c`` (the largest increase of E[B] outside Su *under the model*) is corrected by ``eps``, a
  one-sided upper confidence bound on the model's one-step error of E[B(s') | s, a], estimated from
  held-out real transitions (:func:`model_error_term`). It needs no noise-free run of the real
  system (no simulator), only real transitions the model was not fitted on. The argument behind
  Kushner's bound sums the expected increase of B along the real runs, so ``eps`` must bound the
  mean error *along the policy's own runs*: the transitions must be the policy's real runs (the
  final measurement's held-out episodes), and the bound holds with the stated confidence.
* :func:`grid_check`: on a 2-D state space, the three barrier conditions at every point of a dense
  grid, with a margin ``L r`` between grid points (``r`` the largest distance from a point of the
  set to its nearest grid point, ``L`` a Lipschitz constant): for B, the product of the spectral
  norms of its layers (:func:`barrier_lipschitz`, an upper bound); for the supermartingale increase
  ``E[B(s')|s] - B(s)``, ``L_B (1 + L_step)`` with ``L_step`` the largest spectral norm of the
  closed-loop step's Jacobian over the grid (an estimate, reported as such; the expectation of B
  under the step's Gaussian is L_B-Lipschitz in its mean, and the step's spread is taken as
  locally constant). The conditions are those of the model's step: the check covers the
  model, not the gap between the model and the real system (Delta or the data-only term does).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from scipy import stats
from tensordict import TensorDictBase
from torch import nn

from sbrl._validation import check_positive_int
from sbrl.evaluation import PracticalBound, barrier_bounds, c_martingale_bound, enlarged_by_delta, sampled_conditions
from sbrl.trainers.barrier_phase import imagined_states
from sbrl.modules.expectation import GaussianExpectation
from sbrl.modules.grid_barrier import GridBarrier
from sbrl.objectives.common import masked_max, policy_action, supermartingale_increase


@dataclass
class ModelErrorTerm:
    """The model's one-step error of E[B(s') | s, a] on real transitions: its mean, standard error and upper bound ``epsilon``."""

    epsilon: float
    mean: float
    stderr: float
    transitions: int
    confidence: float

    def as_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def model_error_term(
    barrier, model_env, transitions: TensorDictBase, expectation: GaussianExpectation | None = None, confidence: float = 0.95,
    mask: torch.Tensor | None = None,
) -> ModelErrorTerm:
    """``eps``: the one-sided ``confidence`` upper bound of the mean of ``B(s'_i) - E_model[B(s') | s_i, a_i]``.

    Over the real transitions ``(observation, action, ("next", "observation"))`` of ``transitions``
    (any batch shape) whose state lies outside Su (and where ``mask`` is true, when given: e.g. the
    steps before a run first entered Su, where the stopped process still moves); the model's step
    is taken at the action the data took. Student's t gives the bound; it is clipped at 0 (a model
    that overestimates E[B] needs no correction). Raises ``ValueError`` with fewer than two usable
    transitions or missing keys.

    Example:
        >>> from sbrl.envs import KnownModelEnv, make
        >>> from sbrl.evaluation import rollout_policy
        >>> from sbrl.control import reference_controller
        >>> from sbrl.modules import SoftBarrier
        >>> real = make("sde2d")
        >>> model = KnownModelEnv.from_env(real, seed=0)
        >>> runs = rollout_policy(real, reference_controller(real), episodes=20, seed=1)
        >>> term = model_error_term(SoftBarrier.from_spec(real.safety_spec, hidden=8), model, runs)
        >>> term.transitions, term.epsilon >= 0
        (2000, True)
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} is invalid: expected a number in (0, 1), e.g. 0.95.")
    missing = [k for k in ("observation", "action", ("next", "observation")) if k not in transitions.keys(True)]
    if missing:
        raise ValueError(f"transitions lack the key(s) {missing}; pass real transitions with observation, action and ('next', 'observation').")
    d = model_env.safety_spec.state_dim
    state = transitions.get("observation").reshape(-1, d).to(model_env.device)
    action = transitions.get("action").reshape(state.shape[0], -1).to(model_env.device)
    nxt = transitions.get(("next", "observation")).reshape(-1, d).to(model_env.device)
    keep = ~model_env.safety_spec.is_unsafe(state)
    if mask is not None:
        keep &= mask.reshape(-1).to(keep.device)
    state, action, nxt = state[keep], action[keep], nxt[keep]
    n = int(state.shape[0])
    if n < 2:
        raise ValueError(f"model_error_term needs at least 2 real transitions outside Su, got {n}.")
    mean, std = model_env.transition(state, action)
    expected, _ = (expectation or GaussianExpectation())(barrier.value, mean, std)
    residual = (barrier.value(nxt) - expected).squeeze(-1).double()
    mu, sd = float(residual.mean()), float(residual.std())
    stderr = sd / math.sqrt(n)
    epsilon = max(0.0, mu + float(stats.t.ppf(confidence, n - 1)) * stderr)
    return ModelErrorTerm(epsilon=epsilon, mean=mu, stderr=stderr, transitions=n, confidence=confidence)


def alive_mask(runs: TensorDictBase) -> torch.Tensor:
    """``(episodes, T)``: true at the steps before a run of ``runs`` (with ``("next", "cost")``) first entered Su."""
    cost = runs.get(("next", "cost")).squeeze(-1) > 0
    entered = torch.cumsum(cost.int(), -1) - cost.int()
    return entered == 0


@dataclass
class DataOnlyBound:
    """:func:`data_only_bound`'s result: the corrected bound, the uncorrected one beside it, and their pieces."""

    bound: float
    uncorrected: float
    eta: float
    lam_u: float
    c: float
    horizon: int
    model_error: dict
    vacuous: str | None
    unseen: float = 0.0
    assumption: str = (
        "Kushner's c-martingale bound with c corrected by the model's one-step error of E[B] on held-out real "
        "runs of the policy (a one-sided upper confidence bound), less the unseen allowance of the sampled eta "
        "and c; needs no simulator"
    )

    def as_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def data_only_bound(
    model_env, policy, barrier, heldout_runs: TensorDictBase, episodes: int = 200, seed: int = 0,
    expectation: GaussianExpectation | None = None, confidence: float = 0.95, samples: int = 8192,
) -> DataOnlyBound:
    """``1 - (eta + T (c + eps)) / lam_u - unseen``: the c-martingale bound of ``barrier`` carried to the real system by ``eps``.

    ``eta`` (max B on ``samples`` S0 samples), ``lam_u`` (min B on ``samples`` Su samples) and ``c`` (the largest
    increase of E[B] outside Su at the states of ``episodes`` imagined rollouts of ``policy``, at
    least 0) come from the model; ``eps`` from :func:`model_error_term` on ``heldout_runs``: real
    trajectories ``(episodes, T)`` of the same policy that the model was not fitted on (for example
    :func:`~sbrl.evaluation.rollout_policy`), counted until each first entered Su. ``uncorrected``
    is the same bound with ``eps = 0``: it holds for the model, not necessarily for the real system.
    Both subtract ``unseen`` (:class:`~sbrl.evaluation.SampledConditions`): eta and c are sampled maxima.
    """
    episodes = check_positive_int("episodes", episodes)
    if heldout_runs.ndim != 2:
        raise ValueError(f"heldout_runs must be real trajectories of shape (episodes, T), got batch shape {tuple(heldout_runs.shape)}.")
    expectation = expectation or GaussianExpectation()
    # a copy of the model env with its own generator, so the imagined states depend on the seed only
    lam_u, eta, c, _, _, unseen = sampled_conditions(barrier, model_env.with_safety_spec(model_env.safety_spec, seed=seed), policy, episodes,
                                                     seed, expectation, samples=samples)
    error = model_error_term(barrier, model_env, heldout_runs, expectation, confidence, mask=alive_mask(heldout_runs))
    horizon = int(model_env.horizon)
    bound = c_martingale_bound(eta, c + error.epsilon, horizon, lam_u, unseen)
    vacuous = None
    if bound == 0.0:
        vacuous = f"eta + T (c + eps) = {eta + horizon * (c + error.epsilon):.3g} (+ unseen {unseen:.3g}) >= lam_u = {lam_u:.3g}"
    return DataOnlyBound(
        bound=bound, uncorrected=c_martingale_bound(eta, c, horizon, lam_u, unseen), eta=eta, lam_u=lam_u, c=c, horizon=horizon, unseen=unseen,
        model_error=error.as_dict(), vacuous=vacuous,
    )


def barrier_lipschitz(barrier) -> float:
    """An upper bound on B's Lipschitz constant (Euclidean norms): ``1/4 * prod ||W_i||_2 / min half-width``.

    B = sigmoid(MLP((s - centre) / half_width)) with the input clamped to the box (a 1-Lipschitz
    projection) and 1-Lipschitz activations (ReLU, tanh, ...): the product of the linear layers'
    spectral norms bounds the MLP's constant, the sigmoid contributes 1/4, the normalisation
    ``1 / min half-width``. A pin to 1 on Su is not Lipschitz across Su's boundary; the check treats
    Su apart.
    """
    net = barrier.module
    layers = [m for m in net.mlp.modules() if isinstance(m, nn.Linear)]
    if not layers:
        raise ValueError("barrier_lipschitz needs a barrier whose MLP has nn.Linear layers.")
    product = 1.0
    for layer in layers:
        product *= float(torch.linalg.matrix_norm(layer.weight.detach(), ord=2))
    return 0.25 * product / float(net.half_width.min())


@dataclass
class GridCheck:
    """:func:`grid_check`'s findings: certified values of eta, lam_u and c on the whole set, the bounds they give, and whether the sampled ones survive."""

    points: int
    spacing: list[float]
    lipschitz_barrier: float
    lipschitz_step: float
    eta_grid: float
    lam_u_grid: float
    increase_max_grid: float
    worst_state: list[float]
    eta_certified: float
    lam_u_certified: float
    c_certified: float
    horizon: int
    ville_certified: float | None
    c_martingale_certified: float
    tolerance: float
    holds: dict = field(default_factory=dict)
    notes: str = (
        "B's constant is an upper bound (spectral norms); the closed-loop step's constant is the largest "
        "Jacobian norm over the grid, an estimate; the conditions are those of the model's step"
    )

    def as_dict(self) -> dict:
        return asdict(self)


def _grid(low: torch.Tensor, high: torch.Tensor, per_side: int) -> tuple[torch.Tensor, torch.Tensor]:
    axes = [torch.linspace(float(a), float(b), per_side) for a, b in zip(low, high)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
    return points, (high - low) / (per_side - 1)


def grid_check(
    model_env, policy, barrier, per_side: int = 401, expectation: GaussianExpectation | None = None,
    tolerance: float = 1e-3, eta: float | None = None, lam_u: float | None = None, chunk: int = 16384,
) -> GridCheck:
    """The barrier conditions on all of a 2-D S, from grids of ``per_side`` x ``per_side`` points and Lipschitz margins.

    With ``r`` half a grid cell's diagonal (every point of a box lies within ``r`` of a grid point of
    that box) and the constants of the module docstring:

    * ``eta_certified = max B`` over a grid of S0's box ``+ L_B r`` bounds B on all of S0;
    * ``lam_u_certified = min B`` over the grid points of Su's box inside Su ``- L_B r`` bounds it
      from below on Su (exactly the grid's min for a barrier pinned to 1 on Su);
    * ``c_certified = max(0, max (E[B(s') | s] - B(s)) + L_B (1 + L_step) r)`` over the grid of S
      outside Su bounds the per-step increase of the model's step on all of S outside Su.

    ``worst_state`` is the grid point of the largest increase. From them ``c_martingale_certified`` (Kushner's bound) and ``ville_certified`` (``1 - eta / lam_u``,
    ``None`` unless ``c_certified T`` is within ``tolerance``). ``holds`` says whether the
    supermartingale condition holds on all of S (``c_certified T <= tolerance``) and, when the sampled
    ``eta`` and ``lam_u`` behind a reported bound are given, whether they survive (``eta_certified <=
    eta``, ``lam_u_certified >= lam_u``). Raises ``ValueError`` on a state space that is not 2-D.

    Example:
        >>> from sbrl.envs import KnownModelEnv, make
        >>> from sbrl.control import reference_controller
        >>> from sbrl.modules import SoftBarrier
        >>> real = make("sde2d")
        >>> check = grid_check(KnownModelEnv.from_env(real), reference_controller(real), SoftBarrier.from_spec(real.safety_spec, hidden=8), per_side=21)
        >>> check.points > 21 * 21, check.eta_certified >= check.eta_grid, sorted(check.holds)
        (True, True, ['supermartingale'])
    """
    spec = model_env.safety_spec
    if spec.state_dim != 2:
        raise ValueError(f"grid_check covers 2-D state spaces only; this one has {spec.state_dim} dimensions (use the sampled bounds).")
    per_side = check_positive_int("per_side", per_side)
    if per_side < 2:
        raise ValueError(f"per_side={per_side} is invalid: expected at least 2 grid points per side.")
    expectation = expectation or GaussianExpectation()
    lip_b = barrier_lipschitz(barrier)
    device = model_env.device
    with torch.no_grad():
        s0_points, s0_step = _grid(*[t.cpu() for t in spec.set_box(spec.initial_set)], per_side)
        su_points, su_step = _grid(*[t.cpu() for t in spec.set_box(spec.unsafe_set)], per_side)  # free coordinates over S
        su_points = su_points[spec.is_unsafe(su_points.to(device)).cpu()]
        eta_grid = float(barrier.value(s0_points.to(device)).max())
        lam_u_grid = float(barrier.value(su_points.to(device)).min()) if su_points.numel() else 1.0
    s_points, s_step = _grid(*[t.cpu() for t in spec.state_box()], per_side)
    increase_max, lip_step, worst = -math.inf, 0.0, [math.nan] * spec.state_dim
    for part in s_points.split(chunk):
        part = part.to(device)
        with torch.no_grad():
            inc, _, outside = supermartingale_increase(barrier.value, model_env, policy, part, expectation)
            inc = inc.squeeze(-1).masked_fill(~outside, -math.inf)
            if outside.any() and float(inc.max()) > increase_max:
                increase_max, worst = float(inc.max()), part[int(inc.argmax())].tolist()
        lip_step = max(lip_step, _step_lipschitz(model_env, policy, part[outside]))
    radius = lambda step: 0.5 * float(step.norm())  # noqa: E731
    eta_cert = min(1.0, eta_grid + lip_b * radius(s0_step))
    lam_cert = lam_u_grid if barrier.unsafe_set is not None else max(0.0, lam_u_grid - lip_b * radius(su_step))
    c_cert = max(0.0, increase_max + lip_b * (1 + lip_step) * radius(s_step))
    horizon = int(model_env.horizon)
    holds = {"supermartingale": c_cert * horizon <= tolerance}
    if eta is not None:
        holds["initial"] = eta_cert <= float(eta)
    if lam_u is not None:
        holds["unsafe"] = lam_cert >= float(lam_u)
    ville = max(0.0, 1.0 - eta_cert / lam_cert) if lam_cert > 0 and holds["supermartingale"] else None
    return GridCheck(
        points=int(s_points.shape[0] + s0_points.shape[0] + su_points.shape[0]), spacing=[float(v) for v in s_step],
        lipschitz_barrier=lip_b, lipschitz_step=lip_step, eta_grid=eta_grid, lam_u_grid=lam_u_grid, increase_max_grid=increase_max,
        worst_state=worst,
        eta_certified=eta_cert, lam_u_certified=lam_cert, c_certified=c_cert, horizon=horizon, ville_certified=ville,
        c_martingale_certified=c_martingale_bound(eta_cert, c_cert, horizon, lam_cert), tolerance=tolerance, holds=holds,
    )


class GridTooLarge(ValueError):
    """:func:`grid_lower_bound`'s refusal of a grid of more than ``max_nodes`` nodes (its message gives the size and what to change)."""


def grid_lower_bound(
    env, model_env, policy, axes=None, episodes: int = 200, seed: int = 0, expectation: GaussianExpectation | None = None,
    safe_rate: float | None = None, supermartingale_tolerance: float = 1e-3, iterations: int | None = None,
    stencil: tuple[int, int] = (5, 5), step_cost: float = 0.0, spacing: float = 0.05, fine_spacing: float = 0.005,
    margin: float = 0.2, su_margin: float = 0.5, max_nodes: int = 600_000, progress: bool = False, return_barrier: bool = False,
    samples: int = 8192,
) -> PracticalBound | tuple[PracticalBound, GridBarrier]:
    """The bounds of a barrier synthesised by value iteration on a grid (2-D state spaces), in place of a retrained network.

    Delta and the enlarged Su as :func:`~sbrl.evaluation.practical_lower_bound`; then
    :meth:`GridBarrier.from_value_iteration` of ``policy`` under ``model_env`` on the enlarged Su
    (``axes``, ``iterations``, ``stencil``, ``step_cost``: see there; ``expectation`` is the rule
    both the synthesis and the measured ``c`` use, default :class:`GaussianExpectation`). Without
    ``axes`` the grid is ``spacing`` over S and ``fine_spacing`` over the smallest box that holds
    the box of ``episodes`` imagined runs of the policy widened by ``margin`` (where the runs go)
    and Su's box widened by ``su_margin`` (where the next-step values change fastest: a state
    near Su whose next step can land in a coarse cell pays the coarse cell's error in c); a grid of
    more than ``max_nodes`` nodes is refused before it is built, with its size
    (:class:`GridTooLarge`, a ``ValueError``). The synthesis reads the expectation's deterministic
    rule (:meth:`GaussianExpectation.rule_offsets`) also where ``expectation`` is a Monte Carlo one. Then the same
    bounds, conditions and flags as the retrained barrier gets (:func:`~sbrl.evaluation.barrier_bounds`),
    with the c-martingale bound as the headline and the synthesis's numbers in ``synthesis``
    (with ``return_barrier=True``, ``(bound, barrier)``: for its level sets, or to keep).

    What it assumes: a 2-D state space and the model's one-step Gaussian step (what every bound
    here measures c under). What it buys: the grid's barrier is a supermartingale across the jumps of
    the probability of reaching Su, which a network cannot be (the known answers of
    docs/certificates.md). Cost: memory and time grow with the number of nodes (see
    :meth:`~sbrl.modules.GridBarrier.from_value_iteration`).

    Example:
        >>> from sbrl.envs import KnownModelEnv, make
        >>> from sbrl.control import reference_controller
        >>> real = make("sde2d")
        >>> model = KnownModelEnv.from_env(real, seed=0)
        >>> bound = grid_lower_bound(real, model, reference_controller(real), spacing=0.2, fine_spacing=0.1, episodes=20)
        >>> grid_lower_bound(real, model, reference_controller(real), spacing=0.05, fine_spacing=0.1)
        Traceback (most recent call last):
        ...
        ValueError: fine_spacing=0.1 is invalid: expected a number in (0, spacing=0.05] (the spacing where the runs go is the finer one).
        >>> bound.headline, 0.0 <= bound.c_martingale <= 1.0, bound.synthesis["iterations"] <= real.horizon
        ('c_martingale', True, True)
    """
    if model_env.safety_spec.state_dim != 2:
        raise ValueError(f"grid_lower_bound covers 2-D state spaces only; this one has {model_env.safety_spec.state_dim} dimensions "
                         "(use sbrl.evaluation.practical_lower_bound).")
    if axes is None and not 0 < fine_spacing <= spacing:
        raise ValueError(f"fine_spacing={fine_spacing!r} is invalid: expected a number in (0, spacing={spacing!r}] (the spacing where "
                         "the runs go is the finer one).")
    expectation = expectation or GaussianExpectation()
    delta, enlarged = enlarged_by_delta(env, model_env, policy, seed)
    if axes is None:
        states = imagined_states(enlarged.with_safety_spec(enlarged.safety_spec, seed=seed + 1), policy, episodes)
        low, high = enlarged.safety_spec.state_box()
        unsafe = enlarged.safety_spec.unsafe_set
        su_low, su_high = enlarged.safety_spec.set_box(unsafe)
        box = torch.stack((states.amin(0).cpu() - margin, states.amax(0).cpu() + margin))
        for d in unsafe.dims:  # Su may bound some coordinates only
            box[0, d] = min(float(box[0, d]), float(su_low[d]) - su_margin)
            box[1, d] = max(float(box[1, d]), float(su_high[d]) + su_margin)
        box = box.clamp(low, high)
        axes = GridBarrier.axes_for(enlarged.safety_spec, spacing, ((float(box[0, 0]), float(box[1, 0])),
                                                                   (float(box[0, 1]), float(box[1, 1])), fine_spacing))
    nodes = len(axes[0]) * len(axes[1])
    if nodes > check_positive_int("max_nodes", max_nodes):
        raise GridTooLarge(f"the grid has {nodes} nodes, more than max_nodes={max_nodes}: give a coarser fine_spacing "
                         f"(now {fine_spacing}), explicit axes, or a larger max_nodes (memory peaks near 10 kB a node).")
    barrier = GridBarrier.from_value_iteration(enlarged, policy, axes, iterations=iterations, expectation=expectation,
                                               stencil=stencil, step_cost=step_cost, progress=progress)
    bound = barrier_bounds(barrier, enlarged, policy, delta, episodes=episodes, seed=seed, expectation=expectation, safe_rate=safe_rate,
                           supermartingale_tolerance=supermartingale_tolerance, headline="c_martingale", synthesis=barrier.synthesis,
                           samples=samples)
    return (bound, barrier) if return_barrier else bound


def _step_lipschitz(model_env, policy, states: torch.Tensor) -> float:
    """The largest spectral norm of the Jacobian of ``s -> mean of the model's step under the policy`` at ``states``."""
    if not states.numel():
        return 0.0
    x = states.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        mean, _ = model_env.transition(x, policy_action(policy, x))
        rows = [torch.autograd.grad(mean[:, i].sum(), x, retain_graph=i + 1 < mean.shape[1])[0] for i in range(mean.shape[1])]
    jac = torch.stack(rows, 1)                                                   # (n, d, d)
    return float(torch.linalg.matrix_norm(jac, ord=2).max())


__all__ = [
    "DataOnlyBound", "GridCheck", "ModelErrorTerm", "alive_mask", "barrier_lipschitz", "data_only_bound", "grid_check",
    "GridTooLarge", "grid_lower_bound", "model_error_term",
]
