"""The generative model of the paper: a neural Itô SDE over the state with diagonal noise."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torchsde
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP

from sbrl._validation import check_finite, check_last_dim, check_positive_float, check_positive_int
from sbrl.modules.brownian import GridBrownian
from sbrl.modules.normalizer import Normalizer

SOLVERS = ("euler", "milstein")

SDE_INTERFACE = ("drift", "diffusion", "state_dim", "action_dim")


def check_angles(angles, state_dim: int) -> tuple[int, ...]:
    """``angles`` as a tuple of distinct state indices in ``[0, state_dim)``, or a ``ValueError`` that names them."""
    try:
        out = tuple(int(i) for i in angles)
    except TypeError:
        raise TypeError(f"angles must be a sequence of state indices, got {angles!r}.") from None
    if len(set(out)) != len(out) or any(not 0 <= i < state_dim for i in out) or any(i != a for i, a in zip(out, angles)):
        raise ValueError(f"angles={list(angles)!r} is invalid: expected distinct integer state indices in [0, {state_dim}).")
    return out


def check_sde_interface(sde) -> None:
    """Raise ``TypeError`` unless ``sde`` is an ``nn.Module`` with the :class:`NeuralSDE` interface.

    The interface is ``drift(s, a)`` and ``diffusion(s)`` (batched, ``(*batch, state_dim)`` each,
    the diagonal diffusion of an Itô SDE) and the ints ``state_dim`` and ``action_dim``: a learned
    :class:`NeuralSDE` or known dynamics written by hand.
    """
    missing = [name for name in SDE_INTERFACE if not hasattr(sde, name)]
    if not isinstance(sde, nn.Module) or missing:
        raise TypeError(
            f"sde must be an nn.Module with {', '.join(SDE_INTERFACE)} (the NeuralSDE interface); "
            f"got {type(sde).__name__}" + (f" without {missing}." if missing else ", which is not an nn.Module.")
        )


def euler_maruyama(sde: nn.Module, state: torch.Tensor, action: torch.Tensor, dt: float, z: torch.Tensor) -> torch.Tensor:
    """Euler–Maruyama over ``[0, dt]`` in ``z.shape[0]`` substeps from normals ``z``, the action held.

    Works for any module with the NeuralSDE interface (see :func:`check_sde_interface`); the same
    arithmetic, in the same order, as ``torchsde``'s Euler solver fed by
    :class:`~sbrl.modules.brownian.GridBrownian` with the same ``z``.
    """
    h = dt / z.shape[0]
    for k in range(z.shape[0]):
        state = state + sde.drift(state, action) * h + sde.diffusion(state) * (z[k] * h**0.5)
    return state


def sdeint_step(
    sde: nn.Module, state: torch.Tensor, action: torch.Tensor, dt: float, z: torch.Tensor | None = None, solver: str = "euler"
) -> torch.Tensor:
    """One control step of ``sde`` with ``torchsde.sdeint`` over ``[0, dt]`` and the action held.

    Args:
        sde: a module with the NeuralSDE interface.
        state: ``(*batch, state_dim)``; action: ``(*batch, action_dim)``.
        dt: the control interval.
        z: standard normals of shape ``(substeps, *batch, state_dim)``; their count sets the number
            of substeps. ``None``: one noise-free substep.
        solver: ``"euler"`` (Euler–Maruyama, default) or ``"milstein"``.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r} is not supported; choose one of {SOLVERS}.")
    batch = state.shape[:-1]
    d = sde.state_dim
    if z is None:
        z = torch.zeros(1, *batch, d, device=state.device, dtype=state.dtype)
    if z.shape[1:] != state.shape:
        raise ValueError(f"z has shape {tuple(z.shape)}; expected (substeps, {', '.join(map(str, state.shape))}).")
    substeps = z.shape[0]
    flat_state = state.reshape(-1, d)
    flat_action = action.reshape(-1, sde.action_dim)
    bm = GridBrownian(z.reshape(substeps, -1, d), t0=0.0, step=dt / substeps)
    ts = torch.tensor([0.0, dt], device=state.device, dtype=state.dtype)
    path = torchsde.sdeint(_HeldAction(sde, flat_action), flat_state, ts, bm=bm, method=solver, dt=dt / substeps)
    return path[-1].reshape(state.shape)


class NeuralSDE(nn.Module):
    """``ds = f(s, a) dt + g(s) dW``: drift and diagonal diffusion as MLPs over normalised inputs.

    * ``drift(s, a)``: an MLP on the normalised ``(s, a)`` (control-affine by default, see
      ``control_affine``) whose output is de-normalised by the spread of the finite-difference
      velocities ``(s' - s) / dt`` seen in the data.
    * ``diffusion(s)``: ``floor + scale * softplus(MLP(normalised s))`` > 0, ``scale`` the spread of
      the increments per square-root second in the data; exactly zero in deterministic mode.
    * Both normalisations are buffers set by :meth:`fit_normalization`, so checkpoints carry them.
    * :meth:`step` integrates one control interval with ``torchsde.sdeint`` and the action held;
      :meth:`euler_step` is the same Euler–Maruyama step written out (the fused path); with one
      Euler substep the transition density is the Gaussian of :meth:`transition`.

    Args:
        state_dim (int), action_dim (int): sizes.
        hidden (int): width of the drift MLP. Default 128.
        depth (int): hidden layers of the drift MLP. Default 3.
        diffusion_hidden (int): width of the diffusion MLP. Default 64.
        diffusion_depth (int): hidden layers of the diffusion MLP. Default 2.
        diffusion_floor (float): the smallest diffusion, in state units per sqrt(second). Default 1e-4.
        deterministic (bool): ``g = 0`` (for deterministic environments). Default ``False``.
        activation (type): activation class. Default ``nn.SiLU``.
        control_affine (bool): structure the drift as ``f0(s) + G(s) a`` (one MLP of ``s`` giving
            ``f0`` and the matrix ``G``), true of all four benchmark systems and of most mechanical
            systems; ``False`` gives a plain MLP of ``(s, a)``. Both add a linear skip path on the
            normalised ``(s, a)``. Default ``True``.
        input_clip (float, optional): the normalised state is clamped to ``[-input_clip,
            input_clip]`` (standard deviations of the data the normalisation was fitted on) before
            it enters the networks, so that the drift and diffusion stay bounded far from the data
            instead of extrapolating (without it imagined cartpole rollouts ran away and the policy
            loss exploded; regression test in ``tests/test_train.py``). ``None``: no clamp. Default 6.
        drift_prior (callable, optional): known structure of the drift, ``prior(s) -> (*batch,
            state_dim)`` (a system's :meth:`~sbrl.envs.ControlSystem.kinematics`): the drift is
            ``prior(s) + `` the networks' output, the networks learn only the rest, and the output
            scale is fitted on what the prior leaves of the data's velocities. The prior reads the
            raw state, so neither clamp touches it. It is not a submodule: checkpoints hold only
            the networks, and a loaded model needs the same prior. ``None``: no prior. Default ``None``.
        angles (sequence of int): the state coordinates that are angles (a system's
            :attr:`~sbrl.envs.ControlSystem.angle_coordinates`; cartpole's theta). The networks read
            ``sin`` and ``cos`` of the raw angle in place of its normalised value, so the model is
            periodic in them as the physics is: what it learns at ``theta`` holds at ``theta - 2 pi``,
            where a pole that swings round arrives, and neither clamp bounds them. The drift prior
            still reads the raw state. Default ``()`` (none).
        frame (optional): the frame the networks' drift is written in (a system's
            :meth:`~sbrl.envs.ControlSystem.model_frame`; the rocket's and the quadrotor's body frame,
            :class:`~sbrl.envs.rigid_body.RigidBodyFrame`): the networks also read
            ``frame.features(s)`` (after the clamp box, bounded by ``input_clip``), their output is a
            drift in that frame, turned back by ``frame.to_world(s, .)``, and the output scale is
            fitted on the data's velocities in that frame. A frame whose ``kept_coordinates`` is not
            ``None`` (``RigidBodyFrame(..., invariant=True)``) narrows the networks' state input to
            those coordinates beside its features, and one whose ``isotropic_blocks`` is not
            ``None`` makes the diffusion the mean over each of those blocks (the same in every
            direction of it). A frame may also state the drift's structure
            (``RigidBodyFrame(..., body_fixed_actuators=True)``): ``linear_features(s)``
            (``linear_out_features`` of them) are inputs that only the linear skip path reads;
            ``linear_reads`` (pairs of drift coordinates and the input groups ``"kept"``,
            ``"features"``, ``"linear"`` they read, beside the action) restricts each coordinate's
            linear path, its other weights held at zero; ``fixed_coordinates`` are left to the
            prior alone; ``drift_network=False`` drops the drift network (the drift is then the
            linear path, which :meth:`fit_linear_path` solves exactly); ``constant_diffusion=True``
            makes the diffusion the same at every state. Like the prior it is not a submodule, and
            a loaded model needs the same frame. ``None``: the state's coordinates. Default ``None``.

    Example:
        >>> sde = NeuralSDE(state_dim=2, action_dim=1, hidden=16, depth=1)
        >>> s, a = torch.zeros(5, 2), torch.zeros(5, 1)
        >>> sde.step(s, a, dt=0.1, z=torch.randn(1, 5, 2)).shape
        torch.Size([5, 2])
        >>> mean, std = sde.transition(s, a, dt=0.1)
        >>> bool((std > 0).all())
        True
        >>> periodic = NeuralSDE(state_dim=2, action_dim=1, hidden=16, depth=1, angles=(1,))
        >>> turn = torch.tensor([[0.0, 2 * math.pi]])
        >>> torch.allclose(periodic.drift(s[:1], a[:1]), periodic.drift(s[:1] + turn, a[:1]), atol=1e-5)
        True
    """

    noise_type = "diagonal"
    sde_type = "ito"

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        hidden: int = 128,
        depth: int = 3,
        diffusion_hidden: int = 64,
        diffusion_depth: int = 2,
        diffusion_floor: float = 1e-4,
        deterministic: bool = False,
        activation: type[nn.Module] = nn.SiLU,
        control_affine: bool = True,
        input_clip: float | None = 6.0,
        drift_prior=None,
        angles: Sequence[int] = (),
        frame=None,
    ):
        super().__init__()
        if frame is not None and not all(hasattr(frame, k) for k in ("out_features", "features", "to_body", "to_world")):
            raise TypeError(
                f"frame must have out_features, features, to_body and to_world (a system's model_frame(), "
                f"sbrl.envs.rigid_body.RigidBodyFrame) or be None, got {type(frame).__name__}."
            )
        self.frame = frame
        if drift_prior is not None and not callable(drift_prior):
            raise TypeError(f"drift_prior must be a callable state -> drift (a system's kinematics) or None, got {type(drift_prior).__name__}.")
        self.drift_prior = drift_prior
        self.input_clip = None if input_clip is None else check_positive_float("input_clip", input_clip)
        self.state_dim = check_positive_int("state_dim", state_dim)
        self.action_dim = check_positive_int("action_dim", action_dim)
        check_positive_int("hidden", hidden)
        check_positive_int("depth", depth, allow_zero=True)
        check_positive_int("diffusion_hidden", diffusion_hidden)
        check_positive_int("diffusion_depth", diffusion_depth, allow_zero=True)
        self.diffusion_floor = check_positive_float("diffusion_floor", diffusion_floor)
        self.deterministic = bool(deterministic)
        self.angles = check_angles(angles, state_dim)
        kept = None if frame is None else getattr(frame, "kept_coordinates", None)
        if kept is not None:
            kept = tuple(int(i) for i in kept)
            if not kept or any(not 0 <= i < state_dim for i in kept) or len(set(kept)) != len(kept):
                raise ValueError(f"the frame's kept_coordinates {kept} must be distinct state coordinates in [0, {state_dim}).")
            if self.angles:
                raise ValueError(f"angles={self.angles} and a frame that keeps only {kept} of the state do not combine; drop one of them.")
        self._kept = kept
        # what the frame states of the drift's structure (RigidBodyFrame's body_fixed_actuators): whether a drift network is
        # needed at all, and the coordinates whose drift is the prior's alone (neither it nor the linear path writes them)
        self._drift_network = True if frame is None else bool(getattr(frame, "drift_network", True))
        fixed = () if frame is None else tuple(int(i) for i in getattr(frame, "fixed_coordinates", ()))
        if any(not 0 <= i < state_dim for i in fixed):
            raise ValueError(f"the frame's fixed_coordinates {fixed} must be state coordinates in [0, {state_dim}).")
        free = None
        if fixed:
            free = torch.ones(state_dim)
            free[list(fixed)] = 0.0
        self.register_buffer("_free_mask", free, persistent=False)
        # the diffusion's block mean (identity outside the frame's isotropic blocks); not persistent, like the mask
        blocks = None if frame is None else getattr(frame, "isotropic_blocks", None)
        average = torch.eye(state_dim)
        for block in blocks or ():
            block = list(block)
            if any(not 0 <= i < state_dim for i in block):
                raise ValueError(f"the frame's isotropic block {block} must hold state coordinates in [0, {state_dim}).")
            rows = torch.tensor(block)
            average[rows[:, None], rows] = 1.0 / len(block)
        self.register_buffer("_diffusion_average", average if blocks else None, persistent=False)
        mask = torch.zeros(state_dim, dtype=torch.bool)
        mask[list(self.angles)] = True
        # not persistent: the constructor sets it, so checkpoints keep their keys
        self.register_buffer("_angle_mask", mask, persistent=False)
        # the frame's features that only the linear path reads (after its other features)
        self.linear_features = 0 if frame is None else int(getattr(frame, "linear_out_features", 0))
        normalized = state_dim + len(self.angles) if kept is None else len(kept)
        frame_features = 0 if frame is None else int(frame.out_features)
        # what the networks read of the state: the (kept) normalised state, the frame's features, its linear features
        self.state_features = normalized + frame_features + self.linear_features
        # what the drift and diffusion networks read of that: all but the linear features
        self.network_features = self.state_features - self.linear_features
        # each drift coordinate's inputs to the linear path (None: all of them); the actions are always read
        reads = None if frame is None else getattr(frame, "linear_reads", None)
        if reads is not None:
            groups = {"kept": range(normalized), "features": range(normalized, normalized + frame_features),
                      "linear": range(normalized + frame_features, self.state_features)}
            mask = torch.ones(state_dim, self.state_features + action_dim, dtype=torch.bool)
            for rows, read in reads:
                unknown = set(read) - set(groups)
                if unknown or any(not 0 <= i < state_dim for i in rows):
                    raise ValueError(f"the frame's linear_reads entry {(rows, read)} must name state coordinates in [0, {state_dim}) and groups of {sorted(groups)}.")
                rows = torch.tensor(list(rows), dtype=torch.long)
                mask[rows, : self.state_features] = False
                for group in read:
                    mask[rows[:, None], torch.tensor(list(groups[group]), dtype=torch.long)] = True
            reads = mask
        self.register_buffer("_linear_reads", reads, persistent=False)
        # a frame's constant diffusion (the same noise everywhere): the diffusion network reads a constant 1, not the state
        self._constant_diffusion = bool(getattr(frame, "constant_diffusion", False))
        self.diffusion_features = 1 if self._constant_diffusion else self.network_features
        self.state_norm = Normalizer(state_dim)
        self.action_norm = Normalizer(action_dim)
        self.velocity_norm = Normalizer(state_dim, min_scale=1e-6)
        self.register_buffer("diffusion_scale", torch.ones(state_dim))
        self.register_buffer("normalization_fitted", torch.tensor(False))
        # the raw state is clamped to this box before normalisation (none until fit_normalization gets one)
        self.register_buffer("clamp_low", torch.full((state_dim,), -math.inf))
        self.register_buffer("clamp_high", torch.full((state_dim,), math.inf))
        self.control_affine = bool(control_affine)
        if self.control_affine:
            # f(s, a) = f0(s) + G(s) a: one MLP of s gives f0 and the d x m input matrix G.
            self.drift_net = MLP(
                in_features=self.network_features,
                out_features=state_dim * (1 + action_dim),
                num_cells=[hidden] * depth,
                activation_class=activation,
            )
        else:
            self.drift_net = MLP(
                in_features=self.network_features + action_dim,
                out_features=state_dim,
                num_cells=[hidden] * depth,
                activation_class=activation,
            )
        # A linear skip path on the normalised (s, a): the dominant linear terms (r_dot = v, say) are
        # then fitted exactly instead of approximated by the MLP.
        self.drift_skip = nn.Linear(self.state_features + action_dim, state_dim)
        self.diffusion_net = MLP(
            in_features=self.diffusion_features,
            out_features=state_dim,
            num_cells=[diffusion_hidden] * diffusion_depth,
            activation_class=activation,
        )
        self._mask_linear_path()

    # -- normalisation ---------------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalization(
        self, states: torch.Tensor, actions: torch.Tensor, next_states: torch.Tensor, dt: float,
        state_box=None, action_box=None, clamp_box=None,
    ) -> None:
        """Fit the input and output normalisations from transitions ``(s, a, s')`` of step ``dt``.

        The inputs' normalisations come from the data, or from known boxes where given:
        ``state_box = (low, high)`` (the box of S) and ``action_box`` (the action bounds) map onto
        ``[-1, 1]``, so they cover the whole task whatever the first data visited, and
        ``input_clip`` then counts half-widths of S. The outputs' scales (velocities, diffusion)
        always come from the data. ``clamp_box = (low, high)`` clamps the raw state into that box
        before it is normalised (the model outside S is its value at S's nearest point), whatever
        the normalisation.
        """
        dt = check_positive_float("dt", dt)
        self._check(states, actions)
        check_last_dim("next_states", next_states, self.state_dim)
        check_finite("next_states", next_states)
        if state_box is None:
            self.state_norm.fit(states)
        else:
            self.state_norm.fit_box(*state_box)
        if action_box is None:
            self.action_norm.fit(actions)
        else:
            self.action_norm.fit_box(*action_box)
        if clamp_box is not None:
            low, high = (torch.as_tensor(x, dtype=self.clamp_low.dtype, device=self.clamp_low.device).reshape(-1) for x in clamp_box)
            check_last_dim("clamp_box low", low, self.state_dim)
            check_last_dim("clamp_box high", high, self.state_dim)
            self.clamp_low.copy_(low)
            self.clamp_high.copy_(high)
        # what the drift prior leaves of the increments: the networks' share
        increments = next_states - states - self._prior(states) * dt
        self.velocity_norm.fit(self._to_frame(states, increments).reshape(-1, self.state_dim) / dt)
        increments = increments.reshape(-1, self.state_dim)
        self.diffusion_scale.copy_((increments.std(0) / math.sqrt(dt)).clamp_min(self.diffusion_floor))
        self.normalization_fitted.fill_(True)

    @torch.no_grad()
    def refit_state_normalization(self, states: torch.Tensor) -> None:
        """Refit the state input's normalisation on ``states`` without changing the function the weights compute.

        The first layers that read the normalised state (the drift MLP's, the linear skip's and the
        diffusion MLP's) are re-parametrised for the new mean and scale, so that drift and diffusion
        are unchanged wherever neither the old nor the new ``input_clip`` binds; where the old clip
        bound (states beyond ``input_clip`` standard deviations of the first data), the model now
        sees them. The outputs' scales are left as fitted. For a loop whose policy moves away from
        the first data: :func:`~sbrl.trainers.model_phase.fit_model`'s ``refit_state_input``
        (``algo.loop.model_normalization=data_each_iteration``).

        Example:
            >>> sde = NeuralSDE(2, 1, hidden=8, depth=1)
            >>> s, a = torch.randn(64, 2), torch.randn(64, 1)
            >>> sde.fit_normalization(s, a, s + 0.1, dt=0.1)
            >>> before = sde.drift(s, a)
            >>> sde.refit_state_normalization(3 * s + 1)
            >>> torch.allclose(sde.drift(s, a), before, atol=1e-5)
            True
        """
        check_last_dim("states", states, self.state_dim)
        check_finite("states", states)
        if not bool(self.normalization_fitted):
            raise RuntimeError("refit_state_normalization needs a fitted normalisation: call fit_normalization first.")
        old_mean, old_scale = self.state_norm.mean.clone(), self.state_norm.scale.clone()
        self.state_norm.fit(self._clamped(states.to(self.clamp_low)))
        ratio = self.state_norm.scale / old_scale                     # x_old = ratio * x_new + shift
        shift = (self.state_norm.mean - old_mean) / old_scale
        # the angles' inputs are sin and cos of the raw angle, which no normalisation touches
        ratio, shift = torch.where(self._angle_mask, 1.0, ratio), torch.where(self._angle_mask, 0.0, shift)
        if self._kept is not None:                                     # the input's first columns are the kept coordinates
            ratio, shift = ratio[list(self._kept)], shift[list(self._kept)]
        d = ratio.shape[0]
        for layer in self._state_input_layers():
            weight, bias = layer.weight, layer.bias
            if weight.dim() == 2:                                      # nn.Linear: y = W x + b, W (out, in)
                bias.add_(weight[:, :d] @ shift)
                weight[:, :d].mul_(ratio)
            else:                                                      # EnsembleLinear: y = x W + b, W (E, in, out)
                bias.add_((shift @ weight[:, :d, :]).unsqueeze(1))
                weight[:, :d, :].mul_(ratio[None, :, None])

    def _state_input_layers(self) -> list[nn.Module]:
        """The layers whose input starts with the normalised state: the first of the drift and diffusion MLPs (not the latter's with a constant diffusion), and the skip."""
        def first(net: nn.Module) -> nn.Module:
            return next(m for m in net.modules() if m is not net and hasattr(m, "weight") and hasattr(m, "bias"))
        return [first(self.drift_net), self.drift_skip] + ([] if self._constant_diffusion else [first(self.diffusion_net)])

    # -- coefficients ----------------------------------------------------------------------------
    def _check(self, state: torch.Tensor, action: torch.Tensor | None = None) -> None:
        check_last_dim("state", state, self.state_dim)
        check_finite("state", state)
        if action is not None:
            check_last_dim("action", action, self.action_dim)
            check_finite("action", action)

    def _clamped(self, state: torch.Tensor) -> torch.Tensor:
        """The raw state clamped into the clamp box (``fit_normalization``'s ``clamp_box``; no clamp without one)."""
        return torch.maximum(torch.minimum(state, self.clamp_high), self.clamp_low)

    def _state_input(self, state: torch.Tensor) -> torch.Tensor:
        """What the networks read of ``state``: the clamped normalised state (only the frame's kept coordinates, where it keeps some), the angles as ``sin`` there and ``cos`` appended, then the frame's features and its linear features (which only the linear path reads)."""
        clamped = self._clamped(state)
        s = self.state_norm(clamped)
        if self.input_clip is not None:
            s = s.clamp(-self.input_clip, self.input_clip)
        if self.angles:
            s = torch.cat((torch.where(self._angle_mask, torch.sin(state), s), torch.cos(state[..., list(self.angles)])), dim=-1)
        if self.frame is None:
            return s
        if self._kept is not None:
            s = s[..., list(self._kept)]
        extra = self.frame.features(clamped)
        if self.linear_features:
            extra = torch.cat((extra, self.frame.linear_features(clamped)), dim=-1)
        if self.input_clip is not None:
            extra = extra.clamp(-self.input_clip, self.input_clip)
        return torch.cat((s, extra), dim=-1)

    def _to_frame(self, state: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """A drift-shaped ``x`` in the networks' frame (itself without a ``frame``)."""
        return x if self.frame is None else self.frame.to_body(state, x)

    def _from_frame(self, state: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The networks' drift ``x`` in the state's coordinates (itself without a ``frame``)."""
        return x if self.frame is None else self.frame.to_world(state, x)

    def _prior(self, state: torch.Tensor) -> torch.Tensor | float:
        """The drift prior at the raw ``state`` (0 without one)."""
        return 0.0 if self.drift_prior is None else self.drift_prior(state)

    def _inputs(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The networks' inputs: the state input (:meth:`_state_input`) and the normalised action."""
        return self._state_input(state), self.action_norm(action)

    def _network_drift(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The networks' normalised drift from the state input ``s`` and the normalised action ``a``: the drift network's share plus the linear skip path."""
        return self._network_share(s, a) + self._linear_path(torch.cat((s, a), dim=-1))

    def _linear_path(self, x: torch.Tensor) -> torch.Tensor:
        """The linear skip path on the inputs ``x``, each drift coordinate from the inputs the frame's ``linear_reads`` gives it."""
        layer = self.drift_skip
        if self._linear_reads is None:
            return layer(x)
        if layer.weight.dim() == 2:                                    # nn.Linear: W (out, in)
            return F.linear(x, layer.weight * self._linear_reads, layer.bias)
        return torch.baddbmm(layer.bias, x, layer.weight * self._linear_reads.T)   # EnsembleLinear: W (E, in, out)

    @torch.no_grad()
    def _mask_linear_path(self) -> None:
        """Zero the linear path's weights that the frame's ``linear_reads`` leaves out, so that they stay zero (no gradient reaches them) and a refit's shift of the bias sees only the weights in use."""
        if self._linear_reads is not None:
            weight = self.drift_skip.weight
            weight.mul_(self._linear_reads if weight.dim() == 2 else self._linear_reads.T)

    def _network_share(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The drift network's share of the normalised drift (zero where the frame needs none: ``drift_network=False``)."""
        if not self._drift_network:
            return torch.zeros(*s.shape[:-1], self.state_dim, device=s.device, dtype=s.dtype)
        read = s[..., : self.network_features]
        if self.control_affine:
            out = self.drift_net(read)
            f0, gain = out[..., : self.state_dim], out[..., self.state_dim :]
            return f0 + (gain.unflatten(-1, (self.state_dim, self.action_dim)) @ a.unsqueeze(-1)).squeeze(-1)
        return self.drift_net(torch.cat((read, a), dim=-1))

    def drift(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``f(s, a)``, shape ``(*batch, state_dim)``."""
        raw = self._network_drift(*self._inputs(state, action))
        return self._prior(state) + self._from_frame(state, self._denormalized(raw))

    def _denormalized(self, raw: torch.Tensor) -> torch.Tensor:
        """The networks' normalised drift ``raw`` in state units (in the networks' frame), zero on the frame's fixed coordinates."""
        drift = self.velocity_norm.denormalize(raw)
        return drift if self._free_mask is None else drift * self._free_mask

    @torch.no_grad()
    def fit_linear_path(self, states: torch.Tensor, actions: torch.Tensor, next_states: torch.Tensor, dt: float) -> None:
        """Set the linear skip path to the least-squares fit of the transitions' velocities, given the drift network.

        The target is what the drift prior leaves of ``(s' - s) / dt``, in the networks' frame and
        normalised as the drift's output is; the skip path's weights and bias become the least-squares
        solution for that target less the drift network's share (every member's own, in an
        ensemble), so that the drift's mean squared error on the transitions is the smallest the
        linear path can make it. Where a coordinate's drift is affine in the networks' inputs (the
        velocity's in :class:`~sbrl.envs.rigid_body.RigidBodyFrame` with ``body_fixed_actuators``),
        that is the exact answer at once, which gradient steps reach only slowly (a weight of a
        few units at Adam's 1e-3 per step). Needs the normalisations (:meth:`fit_normalization`).
        For a loop: :func:`~sbrl.trainers.model_phase.fit_model`'s ``linear_least_squares``.

        Example:
            >>> sde = NeuralSDE(2, 1, hidden=8, depth=1)
            >>> s, a = torch.randn(256, 2), torch.randn(256, 1)
            >>> s2 = s + 0.1 * torch.cat((s[:, 1:], 3 * a - s[:, :1]), -1)      # a linear system
            >>> sde.fit_normalization(s, a, s2, dt=0.1)
            >>> with torch.no_grad():                                                # no network share
            ...     _ = sde.drift_net[-1].weight.zero_(), sde.drift_net[-1].bias.zero_()
            >>> sde.fit_linear_path(s, a, s2, dt=0.1)
            >>> torch.allclose(s + 0.1 * sde.drift(s, a), s2, atol=1e-4)
            True
        """
        dt = check_positive_float("dt", dt)
        self._check(states, actions)
        check_last_dim("next_states", next_states, self.state_dim)
        check_finite("next_states", next_states)
        if not bool(self.normalization_fitted):
            raise RuntimeError("fit_linear_path needs a fitted normalisation: call fit_normalization first.")
        states, actions, next_states = (x.reshape(-1, x.shape[-1]) for x in (states, actions, next_states))
        target = self.velocity_norm.normalize(self._to_frame(states, (next_states - states - self._prior(states) * dt) / dt))
        s, a = self._inputs(states, actions)
        # in float64 on the CPU with the SVD driver: inputs the data never moves (a rate that stays 0) give columns of
        # norm ~1e-6, on which the default driver's solution is off by whole units
        inputs = torch.cat((s, a, torch.ones_like(s[..., :1])), dim=-1).double().cpu()
        rest = (target - self._network_share(s, a)).double().cpu()

        # each group of coordinates from the inputs it reads and the bias (without linear_reads: one group, every input)
        reads = torch.ones(self.state_dim, inputs.shape[-1], dtype=torch.bool)
        if self._linear_reads is not None:
            reads[:, :-1] = self._linear_reads.cpu()
        solution = torch.zeros(*rest.shape[:-2], inputs.shape[-1], self.state_dim, dtype=rest.dtype)
        for pattern in torch.unique(reads, dim=0):
            rows = (reads == pattern).all(-1).nonzero().squeeze(-1)
            columns = pattern.nonzero().squeeze(-1)
            solution[..., columns[:, None], rows] = torch.linalg.lstsq(inputs[..., columns], rest[..., rows], driver="gelsd").solution
        if self._free_mask is not None:                                # the prior's coordinates: no linear path
            solution = solution * self._free_mask.double().cpu()
        solution = solution.to(target)
        layer = self.drift_skip
        if layer.weight.dim() == 2:                                    # nn.Linear: W (out, in)
            layer.weight.copy_(solution[:-1].T)
            layer.bias.copy_(solution[-1])
        else:                                                          # EnsembleLinear: W (E, in, out), b (E, 1, out)
            layer.weight.copy_(solution[:, :-1])
            layer.bias.copy_(solution[:, -1:])

    def diffusion(self, state: torch.Tensor) -> torch.Tensor:
        """``g(s) > 0`` (zeros in deterministic mode), shape ``(*batch, state_dim)``."""
        if self.deterministic:
            return torch.zeros_like(state)
        return self._diffusion_of(self.diffusion_net(self._diffusion_input(state)))

    def _diffusion_input(self, state: torch.Tensor) -> torch.Tensor:
        """What the diffusion network reads: the state input as the drift network reads it, or a constant 1 with a frame's ``constant_diffusion``."""
        if self._constant_diffusion:
            return torch.ones(*state.shape[:-1], 1, device=state.device, dtype=state.dtype)
        return self._state_input(state)[..., : self.network_features]

    def _diffusion_of(self, raw: torch.Tensor) -> torch.Tensor:
        """The diffusion from the network's output ``raw``: ``floor + scale * softplus(raw)``, averaged over each of the frame's isotropic blocks."""
        sigma = self.diffusion_floor + self.diffusion_scale * F.softplus(raw)
        return sigma if self._diffusion_average is None else sigma @ self._diffusion_average

    def transition(self, state: torch.Tensor, action: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``s + f dt`` and std ``g sqrt(dt)`` of one Euler–Maruyama step (its exact density)."""
        return state + self.drift(state, action) * dt, self.diffusion(state) * math.sqrt(dt)

    # -- integration -----------------------------------------------------------------------------
    def euler_step(self, state: torch.Tensor, action: torch.Tensor, dt: float, z: torch.Tensor) -> torch.Tensor:
        """Euler–Maruyama over ``[0, dt]`` from normals ``z`` (the fused path): :func:`euler_maruyama`."""
        return euler_maruyama(self, state, action, dt, z)

    def step(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        dt: float,
        z: torch.Tensor | None = None,
        solver: str = "euler",
    ) -> torch.Tensor:
        """One control step: ``torchsde.sdeint`` over ``[0, dt]`` with the action held (:func:`sdeint_step`)."""
        return sdeint_step(self, state, action, dt, z, solver)


class _HeldAction(nn.Module):
    """The SDE of one control interval: a NeuralSDE-like module with the action held (zero-order hold)."""

    noise_type = "diagonal"
    sde_type = "ito"

    def __init__(self, sde: nn.Module, action: torch.Tensor):
        super().__init__()
        self.sde = sde
        self.action = action

    def f(self, t, y):
        return self.sde.drift(y, self.action)

    def g(self, t, y):
        return self.sde.diffusion(y)
