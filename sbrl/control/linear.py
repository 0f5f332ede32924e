"""Linear state feedback: linearise a system at an equilibrium, solve the discrete LQR, act with ``u = u* - K (s - s*)``."""

from __future__ import annotations

import torch
from torch import nn

from sbrl._validation import check_last_dim, check_positive_float, check_positive_int


def linearize(system, state, action) -> tuple[torch.Tensor, torch.Tensor]:
    """The Jacobians ``A = df/ds`` and ``B = df/da`` of ``system.dynamics`` at ``(state, action)``, in float64.

    Example:
        >>> from sbrl.envs import make_system
        >>> A, B = linearize(make_system("sde2d"), torch.zeros(2), torch.zeros(1))
        >>> A.tolist(), B.tolist()
        ([[0.0, 0.8], [0.0, 0.0]], [[0.0], [1.0]])
    """
    check_last_dim("state", torch.as_tensor(state), system.state_dim)
    check_last_dim("action", torch.as_tensor(action), system.action_dim)
    s = torch.as_tensor(state, dtype=torch.float64)
    a = torch.as_tensor(action, dtype=torch.float64)
    double = system.double()
    try:
        A = torch.autograd.functional.jacobian(lambda x: double.dynamics(x, a), s)
        B = torch.autograd.functional.jacobian(lambda u: double.dynamics(s, u), a)
    finally:
        system.float()
    return A, B


def discrete_riccati(Ad, Bd, Q, R, iterations: int = 10_000, tolerance: float = 1e-10) -> tuple[torch.Tensor, torch.Tensor]:
    """``(K, P)`` of the infinite-horizon LQR of the discrete-time pair ``s' = Ad s + Bd u``: the gain and the cost-to-go.

    The discrete Riccati equation is iterated to ``tolerance``; ``u = -K s`` minimises
    ``sum s' Q s + u' R u`` per step, from ``s`` at the cost ``s' P s``. Raises ``RuntimeError`` when it does
    not converge.

    Example:
        >>> K, P = discrete_riccati(torch.tensor([[1.0]]), torch.tensor([[1.0]]), torch.eye(1), torch.eye(1))
        >>> round(float(K), 3), round(float(P), 3)                    # P = (1 + sqrt 5) / 2
        (0.618, 1.618)
    """
    iterations = check_positive_int("iterations", iterations)
    Ad, Bd, Q, R = (torch.as_tensor(x, dtype=torch.float64) for x in (Ad, Bd, Q, R))
    P = Q.clone()
    for _ in range(iterations):
        K = torch.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        update = Q + Ad.T @ P @ (Ad - Bd @ K)
        if bool((update - P).abs().max() <= tolerance * (1 + P.abs().max())):
            return torch.linalg.solve(R + Bd.T @ update @ Bd, Bd.T @ update @ Ad), update
        P = update
    raise RuntimeError(f"the discrete Riccati iteration did not converge in {iterations} steps; is (A, B) stabilisable?")


def discrete_lqr(A, B, Q, R, dt: float, iterations: int = 10_000, tolerance: float = 1e-10) -> torch.Tensor:
    """The gain ``K`` of the infinite-horizon discrete LQR of ``ds/dt = A s + B u`` held for ``dt`` (zero-order hold).

    The continuous pair is discretised exactly (``exp`` of the augmented matrix), then solved by
    :func:`discrete_riccati`. The control ``u = -K s`` minimises ``sum s' Q s + u' R u`` per step.
    Raises ``RuntimeError`` when it does not converge.

    Example:
        >>> K = discrete_lqr(torch.tensor([[0.0, 1.0], [0.0, 0.0]]), torch.tensor([[0.0], [1.0]]), torch.eye(2), torch.eye(1), dt=0.1)
        >>> [round(k, 2) for k in K[0].tolist()]
        [0.92, 1.64]
    """
    dt = check_positive_float("dt", dt)
    A, B = (torch.as_tensor(x, dtype=torch.float64) for x in (A, B))
    n, m = B.shape
    augmented = torch.zeros(n + m, n + m, dtype=torch.float64)
    augmented[:n, :n], augmented[:n, n:] = A, B
    held = torch.linalg.matrix_exp(augmented * dt)
    return discrete_riccati(held[:n, :n], held[:n, n:], Q, R, iterations, tolerance)[0]


class LinearFeedback(nn.Module):
    """``a = clamp(action0 - gain (s - state0), low, high)``: linear feedback around an equilibrium, within the action bounds.

    Args:
        gain: ``(action_dim, state_dim)``.
        state0, action0: the equilibrium.
        low, high: the action bounds.

    Example:
        >>> policy = LinearFeedback([[1.0, 2.0]], [0.0, 0.0], [0.0], [-1.0], [1.0])
        >>> policy(torch.tensor([[0.1, 0.1], [5.0, 0.0]]))
        tensor([[-0.3000],
                [-1.0000]])
    """

    def __init__(self, gain, state0, action0, low, high):
        super().__init__()
        gain = torch.as_tensor(gain, dtype=torch.float32)
        self.register_buffer("gain", gain.reshape(gain.shape[0], -1))
        self.register_buffer("state0", torch.as_tensor(state0, dtype=torch.float32).reshape(-1))
        self.register_buffer("action0", torch.as_tensor(action0, dtype=torch.float32).reshape(-1))
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).reshape(-1))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).reshape(-1))
        if self.gain.shape != (self.action0.numel(), self.state0.numel()):
            raise ValueError(
                f"gain has shape {tuple(self.gain.shape)}; expected (action_dim, state_dim) = "
                f"({self.action0.numel()}, {self.state0.numel()})."
            )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        check_last_dim("state", state, self.state0.numel())
        return (self.action0 - (state - self.state0) @ self.gain.T).clamp(self.low, self.high)

    @classmethod
    def lqr(cls, system, state_weights, action_weights, state0=None, action0=None) -> "LinearFeedback":
        """The discrete LQR of ``system`` linearised at ``(state0, action0)`` (default the origin), with diagonal weights."""
        state0 = torch.zeros(system.state_dim) if state0 is None else torch.as_tensor(state0, dtype=torch.float32)
        action0 = torch.zeros(system.action_dim) if action0 is None else torch.as_tensor(action0, dtype=torch.float32)
        A, B = linearize(system, state0, action0)
        Q = torch.diag(torch.as_tensor(state_weights, dtype=torch.float64))
        R = torch.diag(torch.as_tensor(action_weights, dtype=torch.float64))
        gain = discrete_lqr(A, B, Q, R, system.dt)
        return cls(gain, state0, action0, system.action_low, system.action_high)
