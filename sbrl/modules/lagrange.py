"""The Lagrange multiplier of a CMDP constraint, updated from the measured cost against its limit."""

from __future__ import annotations

import torch
from torch import nn

from sbrl._validation import check_positive_float

MULTIPLIER_RULES = ("adam", "pid", "gradient", "fixed")


class LagrangeMultiplier(nn.Module):
    """``lam >= 0`` for the constraint ``E[cost] <= limit``, raised while the constraint is violated.

    * ``"adam"`` (default, as OmniSafe's ``Lagrange``): ``lam`` is a parameter minimising
      ``-lam * (cost - limit)`` with Adam at ``lr``, clamped at 0 after each step.
    * ``"pid"`` (Stooke et al. 2020, as OmniSafe's ``PIDLagrangian``): with ``e = cost - limit``,
      ``I <- max(0, I + ki * e)``, ``lam = max(0, kp * e + I + kd * max(0, cost - previous cost))``.
    * ``"gradient"`` (FOCOPS's nu): ``lam <- clamp(lam + lr * (cost - limit), 0, max_value)``.
    * ``"fixed"``: ``lam`` stays at ``initial`` (0 for unconstrained PPO, ``algo=ppo``).

    Every rule clamps at 0, and at ``max_value`` when one is given.

    Every quantity the rule carries (the multiplier, Adam's moments through :meth:`state_dict`,
    the PID integral and previous cost) lives in the module's state, so a checkpoint restores it.

    Args:
        limit (float): the constraint's limit.
        rule (str): ``"adam"``, ``"pid"``, ``"gradient"`` or ``"fixed"``.
        initial (float >= 0): the starting multiplier. Default 0.001.
        lr (float > 0): Adam's learning rate. Default 0.035.
        kp, ki, kd (float >= 0): PID gains. Defaults 0.1, 0.01, 0.01.
        max_value (float, optional): the largest multiplier (FOCOPS: nu_max = 2).

    Example:
        >>> lam = LagrangeMultiplier(limit=0.0, rule="pid", initial=0.0, kp=1.0, ki=0.5, kd=0.0)
        >>> lam.update(2.0), lam.update(0.5), lam.update(-10.0)
        (3.0, 1.75, 0.0)
    """

    def __init__(self, limit: float, rule: str = "adam", initial: float = 0.001, lr: float = 0.035,
                 kp: float = 0.1, ki: float = 0.01, kd: float = 0.01, max_value: float | None = None):
        super().__init__()
        if rule not in MULTIPLIER_RULES:
            raise ValueError(f"multiplier rule {rule!r} is unknown; choose one of {MULTIPLIER_RULES}.")
        for name, value in (("initial", initial), ("kp", kp), ("ki", ki), ("kd", kd)):
            if not 0 <= float(value) < float("inf"):
                raise ValueError(f"{name}={value!r} is invalid: expected a finite number >= 0.")
        self.rule = rule
        self.register_buffer("limit", torch.tensor(float(limit)))
        self.lam = nn.Parameter(torch.tensor(float(initial)), requires_grad=rule == "adam")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.lr = check_positive_float("lr", lr)
        self.max_value = float("inf") if max_value is None else check_positive_float("max_value", max_value)
        self.register_buffer("integral", torch.tensor(0.0))
        self.register_buffer("previous_cost", torch.tensor(float("nan")))
        self.optimizer = torch.optim.Adam([self.lam], lr=self.lr) if rule == "adam" else None

    @property
    def value(self) -> float:
        """The current multiplier."""
        return float(self.lam.detach())

    def update(self, cost: float) -> float:
        """One update from the measured ``cost``; returns the new multiplier."""
        cost = float(cost)
        if cost != cost or cost in (float("inf"), float("-inf")):
            raise ValueError(f"the measured cost {cost!r} is not finite; the multiplier cannot be updated.")
        error = cost - float(self.limit)
        if self.rule == "fixed":
            pass
        elif self.rule == "adam":
            self.optimizer.zero_grad(set_to_none=True)
            (-self.lam * error).backward()
            self.optimizer.step()
            with torch.no_grad():
                self.lam.clamp_(0.0, self.max_value)
        elif self.rule == "gradient":
            with torch.no_grad():
                self.lam.add_(self.lr * error).clamp_(0.0, self.max_value)
        else:
            self.integral.copy_(torch.clamp(self.integral + self.ki * error, min=0.0))
            previous = float(self.previous_cost)
            derivative = max(0.0, cost - previous) if previous == previous else 0.0
            with torch.no_grad():
                self.lam.fill_(min(self.max_value, max(0.0, self.kp * error + float(self.integral) + self.kd * derivative)))
        self.previous_cost.fill_(cost)
        return self.value

    def state_dict(self, *args, **kwargs):
        state = super().state_dict(*args, **kwargs)
        if self.optimizer is not None:
            prefix = kwargs.get("prefix", args[1] if len(args) > 1 else "")
            state[prefix + "_optimizer"] = self.optimizer.state_dict()
        return state

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        optimizer_state = state_dict.pop(prefix + "_optimizer", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        if optimizer_state is not None and self.optimizer is not None:
            self.optimizer.load_state_dict(optimizer_state)


def check_multiplier(value) -> LagrangeMultiplier:
    """``value`` if it is a :class:`LagrangeMultiplier`, else a ``TypeError`` that says so."""
    if not isinstance(value, LagrangeMultiplier):
        raise TypeError(f"multiplier must be a sbrl.modules.LagrangeMultiplier, got {type(value).__name__}.")
    return value
