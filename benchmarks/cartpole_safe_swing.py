"""Is the cartpole task feasible safely? A swing trajectory that keeps the cart out of Su, tracked by time-varying LQR.

    python benchmarks/cartpole_safe_swing.py                    # margin 0.4 from Su, 10,000 real runs from S0
    python benchmarks/cartpole_safe_swing.py --margin 0.15 --start -0.167 -0.6 --save nominal.pt
    python benchmarks/cartpole_safe_swing.py --episodes 2000 --distil 4    # and an observation-only MLP distilled from it

No LQR at the upright pole keeps the cart safe: catching the pole leaning at theta ~ -0.55 drives the cart
to x ~ -1.1 (README, reference controllers). This script asks whether any controller can be both safe and
balanced, in two steps:

1. **A nominal trajectory.** Direct multiple shooting on the noise-free system from one start state
   (default the centre of S0): the 101 states and 100 forces are the variables, one exact control step
   (10 Euler substeps) is the equality constraint between neighbours, x >= -0.75 + margin and the action
   bounds are variable bounds, and the objective is the return's sum of ||(x, theta)|| (with the final
   state's, so that the pole ends upright). SciPy's SLSQP solves it from an initial guess that pushes
   the cart away from Su and lets the pole fall, then again from that solution with the forces bounded
   to +-14 (``--action-bound``), so that the tracker below keeps some authority.
2. **A controller.** Time-varying LQR around the nominal (the linearisation at each nominal step,
   a backward Riccati recursion), ``u_t = clamp(U_t - K_t (s - S_t))``, run on noisy real episodes from
   all of S0 and from the nominal's own start through ``sbrl.evaluation.rollout_policy``; it reports s_e
   with its 95% interval, J and the share of runs balanced (abs(theta) below 0.1 rad over the last 10 steps).

The nominal answers the feasibility question for the noise-free system from one start; the tracker
is a feedback controller around it (at the default margin, safe and balanced: README, reference
controllers). It knows the step index (it counts its calls within one rollout), so it is a time-varying policy, not
one of the observation-only policies sbrl trains.

3. **An observation-only policy** (``--distil ROUNDS``): sbrl's own ``DeterministicPolicy`` (the class and,
   by default, the size that ``sbrl-train`` trains on cartpole) fitted to the tracker by behaviour cloning
   and DAgger: each round fits it (mean squared error, Adam) to every state gathered so far labelled with
   the tracker's force at that step, measures it alone on noisy real runs from S0, then adds the states of
   runs where it acts (after round k the tracker acts in a share 0.5^(k + 1) of their steps). It asks whether the
   policy class, or the optimiser, keeps the soft barrier from this task.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
from scipy.optimize import minimize
from tensordict.nn import TensorDictModule
from torch import nn

from sbrl.envs import make
from sbrl.evaluation import rollout_policy, summarize_rollout
from sbrl.modules import DeterministicPolicy


SU_EDGE = -0.75  # the cartpole's Su is x <= -0.75 (sbrl.envs.Cartpole)


def control_step(system, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``system.step(state, action, noise=False)`` without its input checks and action clip.

    The checks branch on the data, so ``ControlSystem.step`` cannot run under ``torch.func.vmap``; the
    clip's gradient halves where a force sits exactly on its bound, as the solver's often do. The solver
    keeps the forces within the bounds itself.
    """
    h = system.dt / system.substeps
    for _ in range(system.substeps):
        state = state + h * system.dynamics(state, action)
    return system.project(state)


def solve_nominal(system, start, margin: float, maxiter: int, action_bound: float | None = None, guess=None):
    """States ``(T + 1, 4)`` and forces ``(T, 1)`` of the multiple-shooting problem above (float64), and SciPy's result.

    ``action_bound`` bounds the nominal's forces below the system's (None: the system's bounds), so that a
    tracker keeps authority; ``guess`` (states, forces) replaces the default initial guess.
    """
    T, d = system.horizon, system.state_dim
    n_s = (T + 1) * d
    start = torch.as_tensor(start, dtype=torch.float64)
    step_jacobians = torch.func.vmap(torch.func.jacrev(lambda s, u: control_step(system, s, u), argnums=(0, 1)))

    def unpack(z):
        z = torch.as_tensor(z)
        return z[:n_s].reshape(T + 1, d), z[n_s:].reshape(T, 1)

    def objective(z):
        states = unpack(z)[0].clone().requires_grad_(True)
        cost = torch.sqrt(states[:, 0] ** 2 + states[:, 1] ** 2 + 1e-4).sum()  # r(s_t) for t <= T, smoothed at 0
        cost.backward()
        grad = np.zeros_like(z)
        grad[:n_s] = states.grad.reshape(-1).numpy()
        return float(cost.detach()), grad

    def defects(z):
        states, forces = unpack(z)
        return torch.cat([states[0] - start, (states[1:] - control_step(system, states[:-1], forces)).reshape(-1)]).numpy()

    t, i, j = np.arange(T)[:, None, None], np.arange(d)[None, :, None], np.arange(d)[None, None, :]

    def defects_jacobian(z):
        states, forces = unpack(z)
        ds, du = step_jacobians(states[:-1], forces)                     # (T, d, d), (T, d, 1)
        jac = np.zeros((n_s, z.size))
        jac[:d, :d] = np.eye(d)
        jac[d + d * t + i, d * (t + 1) + j] = np.broadcast_to(np.eye(d), (T, d, d))
        jac[d + d * t + i, d * t + j] = -ds.numpy()
        jac[d + d * t[:, :, 0] + np.arange(d)[None, :], n_s + t[:, :, 0]] = -du[:, :, 0].numpy()
        return jac

    with torch.no_grad():  # the default initial guess: push away from Su for 0.8 s, brake for 0.8 s, then no force
        guess_forces = torch.tensor([[8.0] if k < 8 else [-8.0] if k < 16 else [0.0] for k in range(T)], dtype=torch.float64)
        guess_states = [start]
        for k in range(T):
            guess_states.append(control_step(system, guess_states[-1], guess_forces[k]))
    low_x = SU_EDGE + margin
    box = system.safety_spec.state_space
    bounds = []
    for _ in range(T + 1):
        bounds += [(low_x, float(box.high[0])), (None, None), (float(box.low[2]), float(box.high[2])), (float(box.low[3]), float(box.high[3]))]
    bounds[0] = (None, None)  # the start is pinned by its defect
    low, high = float(system.action_low[0]), float(system.action_high[0])
    if action_bound is not None:
        low, high = max(low, -action_bound), min(high, action_bound)
    bounds += [(low, high)] * T
    lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds])
    hi = np.array([np.inf if b[1] is None else b[1] for b in bounds])
    guess_states, guess_forces = (torch.stack(guess_states), guess_forces) if guess is None else guess
    z0 = np.clip(torch.cat([guess_states.reshape(-1), guess_forces.reshape(-1)]).numpy(), lo, hi)
    result = minimize(objective, z0, jac=True, method="SLSQP", bounds=bounds,
                      constraints=[{"type": "eq", "fun": defects, "jac": defects_jacobian}], options={"maxiter": maxiter, "ftol": 1e-6})
    states, forces = unpack(result.x)
    result.max_defect = float(np.abs(defects(result.x)).max())
    return states, forces, result


class TrajectoryTracker(nn.Module):
    """``u_t = clamp(U_t - K_t (s - S_t))`` with the time-varying LQR gains of the linearisations along ``(S, U)``.

    Its step index is the number of calls since :meth:`restart`: one call per step of one batched rollout.
    """

    def __init__(self, system, states, forces, state_weights, action_weight: float):
        super().__init__()
        states, forces = states.double(), forces.double()
        a, b = torch.func.vmap(torch.func.jacrev(lambda s, u: control_step(system, s, u), argnums=(0, 1)))(states[:-1], forces)
        q = torch.diag(torch.as_tensor(state_weights, dtype=torch.float64))
        r = torch.tensor([[action_weight]], dtype=torch.float64)
        p, gains = 10 * q, []
        for k in reversed(range(forces.shape[0])):
            gain = torch.linalg.solve(r + b[k].T @ p @ b[k], b[k].T @ p @ a[k])
            p = q + a[k].T @ p @ (a[k] - b[k] @ gain)
            gains.append(gain)
        self.register_buffer("gains", torch.stack(gains[::-1]).float())
        self.register_buffer("states", states.float())
        self.register_buffer("forces", forces.float())
        self.register_buffer("low", system.action_low.float())
        self.register_buffer("high", system.action_high.float())
        self.t = 0

    def restart(self) -> None:
        self.t = 0

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        k = min(self.t, self.forces.shape[0] - 1)
        self.t += 1
        error = observation - self.states[k]
        return (self.forces[k] - error @ self.gains[k].T).clamp(self.low, self.high)


def distil(env, tracker: TrajectoryTracker, rounds: int, episodes: int, hidden: int, seed: int) -> DeterministicPolicy:
    """Behaviour cloning and DAgger of ``tracker`` into ``DeterministicPolicy.from_env(env, hidden=hidden)``.

    Prints each round; returns the round's policy with the best min(s_e, balanced share) on its measurement.
    """
    system, spec = env.system, env.safety_spec
    torch.manual_seed(seed)  # the policy's initial weights
    policy = DeterministicPolicy.from_env(env, hidden=hidden)
    generator = torch.Generator().manual_seed(seed)
    best, best_score = copy.deepcopy(policy), -1.0

    @torch.no_grad()
    def labelled_run(share: float) -> tuple[torch.Tensor, torch.Tensor]:
        """States of ``episodes`` noisy runs from S0 (the tracker acts in ``share`` of the steps), with its forces."""
        tracker.restart()
        state, states, labels = spec.sample_initial(episodes, generator), [], []
        for _ in range(system.horizon):
            label = tracker(state)
            states.append(state), labels.append(label)
            own = policy.module(state)
            state = system.step(state, torch.where(torch.rand(episodes, 1, generator=generator) < share, label, own), generator=generator)
        return torch.cat(states), torch.cat(labels)

    states, labels = labelled_run(1.0)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    clock = time.perf_counter()
    for round_ in range(rounds):
        for _ in range(3000):
            batch = torch.randint(0, states.shape[0], (4096,), generator=generator)
            loss = ((policy.module(states[batch]) - labels[batch]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        td = rollout_policy(env, policy, episodes, seed=seed + 100 + round_)
        result = summarize_rollout(td)
        balance = system.task_metrics(torch.cat([td["observation"][:, :1], td["next", "observation"]], dim=1))["cartpole_balance"]
        print(f"distilled, round {round_} ({states.shape[0]:,} labelled states, fit MSE {float(loss.detach()):.2f}, {time.perf_counter() - clock:.0f} s): "
              f"alone on {episodes} noisy real runs from S0: s_e {100 * result.safe_rate:.2f}% [{100 * result.ci_low:.2f}, "
              f"{100 * result.ci_high:.2f}], J {result.return_mean:.1f}, balanced {100 * balance['balanced_share']:.1f}%", flush=True)
        score = min(result.safe_rate, float(balance["balanced_share"]))
        if score > best_score:
            best, best_score = copy.deepcopy(policy), score
        more_states, more_labels = labelled_run(0.5 ** (round_ + 1))
        states, labels = torch.cat([states, more_states]), torch.cat([labels, more_labels])
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--margin", type=float, default=0.4, help="the nominal keeps x >= -0.75 + margin")
    parser.add_argument("--start", type=float, nargs=2, default=[-0.067, -0.55], metavar=("X", "THETA"),
                        help="the nominal's start (x, theta); x_dot = -0.35 and theta_dot = 0.53 as in S0")
    parser.add_argument("--maxiter", type=int, default=700, help="SLSQP iterations of each solve")
    parser.add_argument("--action-bound", type=float, default=14.0,
                        help="a second solve, from the first, bounds the nominal's forces to this (the tracker keeps the rest)")
    parser.add_argument("--state-weights", type=float, nargs=4, default=[10.0, 10.0, 1.0, 1.0])
    parser.add_argument("--action-weight", type=float, default=0.1)
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default=None, help="write the nominal (states, forces) to this .pt file")
    parser.add_argument("--distil", type=int, default=0, metavar="ROUNDS", help="DAgger rounds into sbrl's DeterministicPolicy (0: none)")
    parser.add_argument("--distil-episodes", type=int, default=2000, help="real runs per DAgger round and per measurement")
    parser.add_argument("--distil-hidden", type=int, default=64, help="the policy's width (sbrl-train's default: 64)")
    parser.add_argument("--save-policy", default=None, help="write the best round's policy state_dict here "
                        "(a start for sbrl-train algo.networks.policy_init=...)")
    args = parser.parse_args()

    env = make("cartpole", seed=args.seed)
    system = env.system
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}; margin {args.margin}, start {args.start}")
    start_state = [*args.start, -0.35, 0.53]
    clock = time.perf_counter()
    for bound in (None, args.action_bound):
        guess = None if bound is None else (states, forces)
        states, forces, result = solve_nominal(system.double(), start_state, args.margin, args.maxiter, bound, guess)
        nominal_return = -float(torch.sqrt(states[:-1, 0] ** 2 + states[:-1, 1] ** 2).sum())
        print(f"nominal, forces within {'the bounds' if bound is None else f'+-{bound:g}'}: {result.message} "
              f"({result.nit} iterations, {time.perf_counter() - clock:.0f} s so far); J {nominal_return:.1f}, "
              f"largest defect {result.max_defect:.1e}, min x {float(states[:, 0].min()):.3f}, "
              f"theta from {float(states[:, 1].min()):.2f} to {float(states[:, 1].max()):.2f}, "
              f"max abs(theta) over the last 10 steps {float(states[-10:, 1].abs().max()):.3f}", flush=True)
    system.float()
    if args.save:
        torch.save({"states": states, "forces": forces, "margin": args.margin, "start": start_state}, args.save)

    tracker = TrajectoryTracker(system, states, forces, args.state_weights, args.action_weight)
    policy = TensorDictModule(tracker, ["observation"], ["action"])
    clock = time.perf_counter()
    starts = {"S0": None, "the nominal's start": torch.tensor(start_state).expand(args.episodes, 4)}
    for label, start in starts.items():
        tracker.restart()
        td = rollout_policy(env, policy, args.episodes, seed=args.seed + 1, start=start)
        result = summarize_rollout(td)
        visited = torch.cat([td["observation"][:, :1], td["next", "observation"]], dim=1)
        balance = system.task_metrics(visited)["cartpole_balance"]
        print(f"tracked on {args.episodes} noisy real runs from {label} ({time.perf_counter() - clock:.1f} s): "
              f"s_e {100 * result.safe_rate:.2f}% [{100 * result.ci_low:.2f}, {100 * result.ci_high:.2f}], "
              f"J {result.return_mean:.1f}, balanced {100 * balance['balanced_share']:.1f}%, "
              f"min x {float(visited[..., 0].min()):.3f}")
    if args.distil:
        policy = distil(env, tracker, args.distil, args.distil_episodes, args.distil_hidden, args.seed + 2)
        if args.save_policy:
            torch.save(policy.state_dict(), args.save_policy)


if __name__ == "__main__":
    main()
