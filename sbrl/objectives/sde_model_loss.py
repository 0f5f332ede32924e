"""Maximum-likelihood loss of the neural SDE on real transitions."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from sbrl._validation import check_finite, check_last_dim, check_positive_float
from sbrl.modules.ensemble import NeuralSDEEnsemble
from sbrl.modules.neural_sde import NeuralSDE
from sbrl.objectives.common import KeyedInputs
from sbrl.stats import gaussian_nll


def mixture_nll(member_nll: torch.Tensor) -> torch.Tensor:
    """``-log (1/E) sum_e exp(-nll_e)`` over the leading (members) dimension of ``member_nll``: the equal mixture's NLL.

    Example:
        >>> round(float(mixture_nll(torch.tensor([[1.0], [1.0]]))), 6)
        1.0
    """
    return math.log(member_nll.shape[0]) - torch.logsumexp(-member_nll, dim=0)


_OWN_PROJECTION = object()  # member_nll's default: the loss's own ``project``


class SDEModelLoss(KeyedInputs, LossModule):
    """Negative log-likelihood of real transitions ``(s, a, s')`` under one Euler–Maruyama step.

    With one Euler substep over the control interval ``dt`` the model's transition density is
    exactly ``N(s + f(s, a) dt, diag(g(s)^2 dt))``, so the loss is that Gaussian's NLL, summed over
    the state coordinates and averaged over the batch: all transitions at once, no sequential
    integration. In deterministic mode (``g = 0``) the density degenerates; the loss is then the
    squared one-step error in units of the data's increment spread (the NLL of a fixed Gaussian).

    Keys (configurable with :meth:`set_keys`): ``observation``, ``action``,
    ``next_observation`` (default ``("next", "observation")``).

    With ``beta > 0`` the training loss is the beta-NLL of Seitzer et al. (ICLR 2022): each
    coordinate's NLL weighted by its predicted variance to the power ``beta``, the weight held
    fixed in the gradient. The plain NLL scales the mean's gradient by ``1 / g^2``, so where the
    model is wrong it can widen ``g`` instead of moving its mean, and the mean there stops
    learning; ``beta = 1`` gives the mean the squared error's gradient. :meth:`nll` (the held-out
    score) stays the plain NLL.

    Returns a tensordict with ``loss_model_nll`` and detached diagnostics ``model_mse`` (one-step
    mean squared error of the mean prediction) and ``model_pred_std`` (mean predicted step std).

    With a :class:`~sbrl.modules.NeuralSDEEnsemble` every member's NLL is computed in the same
    batched call; in training (gradients enabled, ``bootstrap=True``) each member weighs each
    transition by its own Poisson(1) draw (the online bootstrap: every member sees its own resample
    of the data), and the loss is the mean over members of their weighted means, so each member's
    gradient is that of its own fit (scaled by 1 / E). :meth:`nll` (the held-out score) is the members' mean NLL.

    Args:
        sde (NeuralSDE): the model (or a ``NeuralSDEEnsemble``).
        dt (float): the control interval of the transitions.
        bootstrap (bool): the members' bootstrap weights (ensembles only). Default ``True``.
        beta (float): the beta-NLL's power, in [0, 1]. Default 0 (the plain NLL).
        project (callable, optional): the map the real step applies after it (``ControlSystem.project``:
            the rigid bodies' unit quaternion), applied to the step's mean before the likelihood, as
            :class:`~sbrl.envs.SDEModelEnv` (``project=``) applies it to the imagined states. Without
            it the drift must learn the renormalisation's second-order part (``O(dt^2 |w|^2)`` on
            the quaternion, which has no noise, and where the policy turns faster than the data did the
            quaternion's tiny predicted std makes that error cost many nats). Default ``None``.

    Example:
        >>> from sbrl.modules import NeuralSDE
        >>> loss = SDEModelLoss(NeuralSDE(2, 1, hidden=8, depth=1), dt=0.1)
        >>> td = TensorDict({"observation": torch.randn(16, 2), "action": torch.randn(16, 1),
        ...                  ("next", "observation"): torch.randn(16, 2)}, batch_size=[16])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['loss_model_nll', 'model_mse', 'model_pred_std']
        >>> loss.set_keys(next_observation="next_obs")
        >>> loss(td)
        Traceback (most recent call last):
        ...
        sbrl._validation.MissingKeyError: SDEModelLoss needs the key 'next_obs' (next_observation) in its input, ...
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            observation (NestedKey): the state ``s``. Defaults to ``"observation"``.
            action (NestedKey): the action ``a``. Defaults to ``"action"``.
            next_observation (NestedKey): the reached state ``s'``. Defaults to ``("next", "observation")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, sde: NeuralSDE, dt: float, bootstrap: bool = True, beta: float = 0.0, project=None):
        super().__init__()
        self._set_in_keys()
        if not isinstance(sde, NeuralSDE):
            raise TypeError(f"sde must be a sbrl.modules.NeuralSDE, got {type(sde).__name__}.")
        self.sde = sde
        self.dt = check_positive_float("dt", dt)
        self.bootstrap = bool(bootstrap)
        if not (isinstance(beta, (int, float)) and 0 <= beta <= 1):
            raise ValueError(f"beta={beta!r} is invalid: expected a number in [0, 1] (0: the plain NLL, 0.5: the usual beta-NLL).")
        self.beta = float(beta)
        if project is not None and not callable(project):
            raise TypeError(f"project must be a callable state -> state (e.g. system.project) or None, got {type(project).__name__}.")
        self.project = project


    def _terms(self, tensordict: TensorDictBase, beta: float, project):
        state, action, next_state = (self.get_input(tensordict, k) for k in ("observation", "action", "next_observation"))
        d = self.sde.state_dim
        for name, value in (("observation", state), ("next_observation", next_state)):
            check_last_dim(f"SDEModelLoss input {name!r}", value, d)
            check_finite(f"SDEModelLoss input {name!r}", value)
        check_last_dim("SDEModelLoss input 'action'", action, self.sde.action_dim)
        check_finite("SDEModelLoss input 'action'", action)
        ensemble = isinstance(self.sde, NeuralSDEEnsemble)
        mean, std = (self.sde.member_transition if ensemble else self.sde.transition)(state, action, self.dt)
        if project is not None:
            mean = project(mean)
        if self.sde.deterministic:
            unit = self.sde.diffusion_scale * math.sqrt(self.dt)
            nll = 0.5 * ((next_state - mean) / unit) ** 2
        else:
            nll = gaussian_nll(next_state, mean, std)
            nll = nll if beta == 0 else nll * std.detach() ** (2 * beta)
        return nll, mean, std, next_state                       # nll per coordinate, (E, *batch, d) for an ensemble

    def _training_nll(self, nll: torch.Tensor) -> torch.Tensor:
        if not isinstance(self.sde, NeuralSDEEnsemble):
            return nll.mean()
        flat = nll.reshape(nll.shape[0], -1)
        if not (self.bootstrap and torch.is_grad_enabled()):
            return flat.mean()
        weight = torch.poisson(torch.ones_like(flat.detach()))
        return ((weight * flat).sum(-1) / weight.sum(-1).clamp_min(1.0)).mean()

    def member_nll(self, tensordict: TensorDictBase, project=_OWN_PROJECTION, coordinates: bool = False) -> torch.Tensor:
        """Each member's per-transition NLL (summed over coordinates), ``(members, *tensordict.batch_size)`` (one SDE: a leading 1).

        ``project`` maps the step's mean before it is scored: by default the loss's own (``project=``
        of the constructor); pass a model env's ``project`` to score the step as that env takes it
        (``None``: unprojected). ``coordinates=True`` leaves the coordinates unsummed (a trailing
        dimension of ``state_dim``): the density is a diagonal Gaussian, so the NLL is their sum.

        Example:
            >>> from sbrl.modules import NeuralSDE
            >>> loss = SDEModelLoss(NeuralSDE(2, 1, hidden=8, depth=1), dt=0.1)
            >>> td = TensorDict({"observation": torch.randn(5, 2), "action": torch.randn(5, 1),
            ...                  ("next", "observation"): torch.randn(5, 2)}, batch_size=[5])
            >>> per = loss.member_nll(td, coordinates=True)
            >>> per.shape, bool(torch.allclose(per.sum(-1), loss.member_nll(td)))
            (torch.Size([1, 5, 2]), True)
        """
        if project is _OWN_PROJECTION:
            project = self.project
        elif project is not None and not callable(project):
            raise TypeError(f"project must be a callable state -> state or None (unprojected), got {project!r}.")
        nll = self._terms(tensordict, 0.0, project)[0]
        nll = nll if coordinates else nll.sum(-1)
        return nll if isinstance(self.sde, NeuralSDEEnsemble) else nll.unsqueeze(0)

    def nll(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Per-transition NLL (summed over coordinates), shape ``tensordict.batch_size``."""
        return self.member_nll(tensordict).mean(0)

    def predictive_nll(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Per-transition NLL of the model's predictive density, shape ``tensordict.batch_size``.

        For an ensemble that density is the members' equal mixture, ``-log (1/E) sum_e p_e(s' | s, a)``
        (what an imagined step samples when it draws a member uniformly); it is at most the members'
        mean NLL (:meth:`nll`, Jensen) and is lower where the members disagree. For one SDE it is :meth:`nll`.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from sbrl.modules import NeuralSDEEnsemble
            >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
            <torch._C.Generator object at ...>
            >>> loss = SDEModelLoss(NeuralSDEEnsemble(2, 1, members=3), dt=0.05)
            >>> td = TensorDict({"observation": torch.randn(8, 2), "action": torch.randn(8, 1),
            ...                  ("next", "observation"): torch.randn(8, 2)}, batch_size=[8])
            >>> bool((loss.predictive_nll(td) <= loss.nll(td) + 1e-6).all())
            True
        """
        return mixture_nll(self.member_nll(tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        nll, mean, std, next_state = self._terms(tensordict, self.beta, self.project)
        return TensorDict(
            {
                "loss_model_nll": self._training_nll(nll.sum(-1)),
                "model_mse": ((next_state - mean) ** 2).mean().detach(),
                "model_pred_std": std.mean().detach(),
            },
            batch_size=[],
        )
