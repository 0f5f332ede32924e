"""Is the cartpole task feasible safely? A swing trajectory that keeps the cart out of Su, tracked by time-varying LQR.

    python benchmarks/cartpole_safe_swing.py                    # margin 0.4 from Su, 10,000 real runs from S0
    python benchmarks/cartpole_safe_swing.py --margin 0.15 --start -0.167 -0.6 --save nominal.pt
    python benchmarks/cartpole_safe_swing.py --episodes 2000 --distil 4    # and an observation-only MLP distilled from it
    python benchmarks/cartpole_safe_swing.py --load nominal.pt --distil 6  # the saved nominal, without solving again
    python benchmarks/cartpole_safe_swing.py --load nominal.pt --state-weights 10 30 1 1 --label-noise 0 1 2 4 \
        --save-policy swing.pt --certify 2000                             # distilled with injected noise, then its bounds

No LQR at the upright pole keeps the cart safe: catching the pole leaning at theta ~ -0.55 drives the cart
to x ~ -1.1. This script asks whether any controller can be both safe and
balanced, in two steps:

1. **A nominal trajectory.** Direct multiple shooting on the noise-free system from one start state
   (default the centre of S0), by sbrl's own planner (:func:`sbrl.control.trajectory.plan_trajectory`): the 101 states and 100 forces are the variables, one exact
   control step (10 Euler substeps) is the equality constraint between neighbours, x >= -0.75 + margin
   is its clearance constraint, the velocities stay in S's box and the forces within their bounds, and
   the objective is the return's sum of ||(x, theta)|| (with the final state's, so that the pole ends
   upright). SciPy's SLSQP solves it from an initial guess that pushes the cart away from Su and lets
   the pole fall, then again from that solution with the forces bounded to +-14 (``--action-bound``),
   so that the tracker below keeps some authority.
2. **A controller.** Time-varying LQR around the nominal (:class:`sbrl.control.trajectory.TrajectoryTracker`:
   the linearisation at each nominal step, a backward Riccati recursion), ``u_t = clamp(U_t - K_t (s - S_t))``, run on noisy real episodes from
   all of S0 and from the nominal's own start through ``sbrl.evaluation.rollout_policy``; it reports s_e
   with its 95% interval, J and the share of runs balanced (abs(theta) below 0.1 rad over the last 10 steps).

The nominal answers the feasibility question for the noise-free system from one start; the tracker
is a feedback controller around it (at the default margin, safe and balanced: the reference
controllers). It knows the step index (it counts its calls within one rollout), so it is a time-varying policy, not
one of the observation-only policies sbrl trains.

3. **An observation-only policy** (``--distil ROUNDS``): sbrl's own ``DeterministicPolicy`` (the class and,
   by default, the size that ``sbrl-train`` trains on cartpole) fitted to the tracker by behaviour cloning
   and DAgger: each round fits it (mean squared error, Adam) to every state gathered so far labelled with
   the tracker's force at that step, measures it alone on noisy real runs from S0, then adds the states of
   runs where it acts (after round k the tracker acts in a share 0.5^(k + 1) of their steps). It asks whether the
   policy class, or the optimiser, keeps the soft barrier from this task. ``--label-noise SIGMA ...``
   distils instead by one behaviour-cloning fit on the tracker's own runs with its forces perturbed
   (DART, :func:`distil_with_noise`): its labels keep the step index the tracker used, and it was
   safe on every seed tried where the DAgger rounds alternate.
4. **Its certificate** (``--certify STEPS``): the distilled policy's safe probability on
   ``--truth-runs`` real runs, then the evaluator's bounds of it (:func:`sbrl.evaluation.practical_lower_bound`
   with the known model and a fresh barrier): a known answer for the bounds on a 4-D system.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
from tensordict.nn import TensorDictModule

from sbrl.control.trajectory import PlannedTrajectory, TrajectoryTracker, noise_free_step, plan_trajectory
from sbrl.envs import KnownModelEnv, make
from sbrl.evaluation import practical_lower_bound, rollout_policy, summarize_rollout
from sbrl.modules import DeterministicPolicy, SoftBarrier


def solve_nominal(env, step, start, margin: float, maxiter: int, action_bound: float | None = None, guess=None) -> PlannedTrajectory:
    """The multiple-shooting problem above through :func:`sbrl.control.trajectory.plan_trajectory` (float64), on ``step``
    (the system's :func:`~sbrl.control.trajectory.noise_free_step`).

    The cart keeps ``margin`` outside Su (the planner's clearance constraint) and the velocities
    inside S's box; ``action_bound`` bounds the nominal's forces below the system's (None: the
    system's bounds), so that a tracker keeps authority; ``guess`` (states, forces) replaces the
    default initial guess.
    """
    system, spec = env.system, copy.deepcopy(env.safety_spec).double()
    start = torch.as_tensor(start, dtype=torch.float64)
    if guess is None:  # push away from Su for 0.8 s, brake for 0.8 s, then no force
        forces = torch.tensor([[8.0] if k < 8 else [-8.0] if k < 16 else [0.0] for k in range(system.horizon)], dtype=torch.float64)
        states = [start]
        with torch.no_grad():
            for k in range(system.horizon):
                states.append(step(states[-1].unsqueeze(0), forces[k : k + 1]).squeeze(0))
        guess = (torch.stack(states), forces)
    low, high = system.action_low.double(), system.action_high.double()
    if action_bound is not None:
        low, high = low.clamp(min=-action_bound), high.clamp(max=action_bound)
    box_low, box_high = spec.state_box()
    inf = torch.tensor([float("inf")] * 2, dtype=torch.float64)
    return plan_trajectory(step, start, system.horizon, spec.reward, low, high,
                           state_low=torch.cat([-inf, box_low[2:]]), state_high=torch.cat([inf, box_high[2:]]),
                           unsafe_margin=spec.unsafe_margin, clearance=margin, guess=guess, maxiter=maxiter)


def measured(env, policy, episodes: int, seed: int, start=None):
    """``(summary, balance, visited)`` of ``episodes`` noisy real runs: s_e and J, the cartpole balance metrics, the ``(episodes, T + 1, d)`` states."""
    td = rollout_policy(env, policy, episodes, seed=seed, start=start)
    visited = torch.cat([td["observation"][:, :1], td["next", "observation"]], dim=1)
    return summarize_rollout(td), env.system.task_metrics(visited)["cartpole_balance"], visited


def distil(env, tracker: TrajectoryTracker, rounds: int, episodes: int, hidden: int, seed: int,
           linear_labels: bool = False) -> DeterministicPolicy:
    """Behaviour cloning and DAgger of ``tracker`` into ``DeterministicPolicy.from_env(env, hidden=hidden)``.

    With ``linear_labels`` only the states where the tracker is in its linear regime (its force
    before the clip within the bounds) are labelled: further from the nominal its clipped force is
    no expert's. Measured on the default nominal (2000 runs a round, 2026-12-18): rounds 0-5 with
    every label 35.5 / 100 / 100 / 100 / 100 / 100% safe and 81.1 / 91.0 / 70.8 / 92.4 / 82.1 / 93.9%
    balanced; with linear labels 38.4 / 99.55 / 99.60 / 99.95 / 99.05 / 98.6% safe and 56.8 / 62.9 /
    80.3 / 86.7 / 95.7 / 94.3% balanced. Neither is better on both, so every label is the default.
    Prints each round; returns the round's policy with the best
    min(s_e, balanced share) on its measurement.
    """
    system, spec = env.system, env.safety_spec
    torch.manual_seed(seed)  # the policy's initial weights
    policy = DeterministicPolicy.from_env(env, hidden=hidden)
    generator = torch.Generator().manual_seed(seed)
    best, best_score = copy.deepcopy(policy), -1.0

    @torch.no_grad()
    def labelled_run(share: float) -> tuple[torch.Tensor, torch.Tensor]:
        """States of ``episodes`` noisy runs from S0 (the tracker acts in ``share`` of the steps), with its forces."""
        state, states, labels = spec.sample_initial(episodes, generator), [], []
        for t in range(system.horizon):
            raw = tracker.unclamped(t, state)
            label = raw.clamp(tracker.low, tracker.high)
            keep = ((raw >= tracker.low) & (raw <= tracker.high)).all(-1) if linear_labels else torch.ones(episodes, dtype=torch.bool)
            states.append(state[keep]), labels.append(label[keep])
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
        result, balance, _ = measured(env, policy, episodes, seed + 100 + round_)
        print(f"distilled, round {round_} ({states.shape[0]:,} labelled states, fit MSE {float(loss.detach()):.2f}, {time.perf_counter() - clock:.0f} s): "
              f"alone on {episodes} noisy real runs from S0: s_e {100 * result.safe_rate:.2f}% [{100 * result.ci_low:.2f}, "
              f"{100 * result.ci_high:.2f}], J {result.return_mean:.1f}, balanced {100 * balance['balanced_share']:.1f}%", flush=True)
        score = min(result.safe_rate, float(balance["balanced_share"]))
        if score > best_score:
            best, best_score = copy.deepcopy(policy), score
        more_states, more_labels = labelled_run(0.5 ** (round_ + 1))
        states, labels = torch.cat([states, more_states]), torch.cat([labels, more_labels])
    return best


def distil_with_noise(env, tracker: TrajectoryTracker, sigmas: list[float], episodes: int, hidden: int, seed: int,
                      steps: int = 12_000) -> DeterministicPolicy:
    """Behaviour cloning of ``tracker`` on runs with injected noise (DART): one fit, no DAgger rounds.

    For each ``sigma`` the tracker drives ``episodes`` noisy real runs from S0 with its forces
    perturbed by N(0, sigma^2) (then clipped); every visited state is labelled with its
    unperturbed force at that step. The perturbations spread the states around the tracker's own
    tube while the step index of each label stays the one the tracker used there, so the labels are
    consistent; DAgger's states come from the policy's own runs, where the time-varying tracker's
    label at step t can disagree with the label of a neighbouring state at another step. The policy
    is fitted by mean squared error (Adam, rate 1e-3 annealed over ``steps`` steps of 4096 states)
    and measured alone on ``episodes`` noisy real runs from S0.
    """
    system, spec = env.system, env.safety_spec
    torch.manual_seed(seed)  # the policy's initial weights
    policy = DeterministicPolicy.from_env(env, hidden=hidden)
    generator = torch.Generator().manual_seed(seed)
    states, labels = [], []
    with torch.no_grad():
        for sigma in sigmas:
            state = spec.sample_initial(episodes, generator)
            for t in range(system.horizon):
                label = tracker.act(t, state)
                states.append(state), labels.append(label)
                noisy = (label + sigma * torch.randn(label.shape, generator=generator)).clamp(tracker.low, tracker.high)
                state = system.step(state, noisy, generator=generator)
    states, labels = torch.cat(states), torch.cat(labels)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    clock = time.perf_counter()
    for _ in range(steps):
        batch = torch.randint(0, states.shape[0], (4096,), generator=generator)
        loss = ((policy.module(states[batch]) - labels[batch]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    result, balance, _ = measured(env, policy, episodes, seed + 100)
    print(f"distilled with label noise {sigmas} ({states.shape[0]:,} labelled states, fit MSE {float(loss.detach()):.2f}, "
          f"{time.perf_counter() - clock:.0f} s): alone on {episodes} noisy real runs from S0: s_e {100 * result.safe_rate:.2f}% "
          f"[{100 * result.ci_low:.2f}, {100 * result.ci_high:.2f}], J {result.return_mean:.1f}, "
          f"balanced {100 * balance['balanced_share']:.1f}%", flush=True)
    return policy


def certify(env, policy, steps: int, runs: int, seed: int) -> None:
    """The evaluator's bounds of ``policy`` against its safe probability on ``runs`` real runs (a known answer, up to sampling).

    :func:`sbrl.evaluation.practical_lower_bound` with the known model (Delta = 0), a fresh
    ``SoftBarrier.from_spec`` pinned to 1 on Su, a fixed lie weight of 10 and the log S0 term,
    ``steps`` retraining steps (annealed). A bound above the measured probability is printed as FALSE.
    """
    clock, safe = time.perf_counter(), 0
    for k, start in enumerate(range(0, runs, 5000)):
        td = rollout_policy(env, policy, min(5000, runs - start), seed=seed + 200 + k)
        safe += int((td.get(("next", "cost")).squeeze(-1).amax(-1) == 0).sum())
    truth = safe / runs
    print(f"the distilled policy on {runs} noisy real runs from S0: safe in {safe} ({100 * truth:.3f}%)", flush=True)
    torch.manual_seed(seed)
    bound = practical_lower_bound(
        env, KnownModelEnv.from_env(env, batch_size=None, seed=seed), policy, SoftBarrier.from_spec(env.safety_spec),
        steps=steps, safe_rate=truth, pin_unsafe=True,
        loss_kwargs={"lie_weight": 10.0, "adaptive_lie_weight": False, "initial_loss": "log"},
    )
    shown = {name: "null" if getattr(bound, name) is None else f"{getattr(bound, name):.5f} ({'valid' if bound.valid[name] else 'FALSE: above it'})"
             for name in ("practical", "ville", "c_martingale")}
    print(f"a fresh barrier, {steps} steps ({time.perf_counter() - clock:.0f} s): practical {shown['practical']}, Ville {shown['ville']}, "
          f"c-martingale {shown['c_martingale']}; eta {bound.eta:.2e}, max B imagined {bound.max_imagined:.2e}, "
          f"c {bound.c:.2e} per step, unseen {bound.unseen:.4f}", flush=True)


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
    parser.add_argument("--load", default=None, help="read the nominal from a file of --save instead of solving for it")
    parser.add_argument("--distil", type=int, default=0, metavar="ROUNDS", help="DAgger rounds into sbrl's DeterministicPolicy (0: none)")
    parser.add_argument("--distil-episodes", type=int, default=2000, help="real runs per DAgger round and per measurement")
    parser.add_argument("--distil-hidden", type=int, default=64, help="the policy's width (sbrl-train's default: 64)")
    parser.add_argument("--linear-labels", action="store_true",
                        help="label only the states where the tracker's force is not clipped (its linear regime)")
    parser.add_argument("--label-noise", type=float, nargs="+", default=None, metavar="SIGMA",
                        help="distil by behaviour cloning on the tracker's runs with its forces perturbed by N(0, SIGMA^2), "
                             "one set of --distil-episodes runs per SIGMA (DART; instead of --distil's DAgger rounds)")
    parser.add_argument("--certify", type=int, default=0, metavar="STEPS",
                        help="the distilled policy's bounds: a fresh barrier retrained STEPS steps by practical_lower_bound "
                             "with the known model (0: none)")
    parser.add_argument("--truth-runs", type=int, default=20_000, help="real runs that measure the distilled policy's safe probability")
    parser.add_argument("--save-policy", default=None, help="write the distilled policy's state_dict here (DAgger: the best round's) "
                        "(a start for sbrl-train algo.networks.policy_init=...)")
    args = parser.parse_args()

    env = make("cartpole", seed=args.seed)
    system = env.system
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}; margin {args.margin}, start {args.start}")
    start_state = [*args.start, -0.35, 0.53]
    step = noise_free_step(KnownModelEnv.from_env(env, batch_size=None))  # the exact control step, float64, without the clip
    clock = time.perf_counter()
    if args.load:
        saved = torch.load(args.load, weights_only=True)
        states, forces, start_state = saved["states"], saved["forces"], [float(v) for v in saved["start"]]
        print(f"nominal from {args.load} (margin {saved['margin']}, start {saved['start']}): min x {float(states[:, 0].min()):.3f}")
    for bound in () if args.load else (None, args.action_bound):
        guess = None if bound is None else (states, forces)
        result = solve_nominal(env, step, start_state, args.margin, args.maxiter, bound, guess)
        states, forces = result.states, result.actions
        print(f"nominal, forces within {'the bounds' if bound is None else f'+-{bound:g}'}: {result.message} "
              f"({result.iterations} iterations, {time.perf_counter() - clock:.0f} s so far); J {result.total_reward:.1f}, "
              f"largest defect {result.max_defect:.1e}, min x {float(states[:, 0].min()):.3f}, "
              f"theta from {float(states[:, 1].min()):.2f} to {float(states[:, 1].max()):.2f}, "
              f"max abs(theta) over the last 10 steps {float(states[-10:, 1].abs().max()):.3f}", flush=True)
    if args.save:
        torch.save({"states": states, "forces": forces, "margin": args.margin, "start": start_state}, args.save)

    tracker = TrajectoryTracker(step, states, forces, args.state_weights,
                                [args.action_weight], system.action_low, system.action_high)
    policy = TensorDictModule(tracker, ["observation"], ["action"])
    clock = time.perf_counter()
    starts = {"S0": None, "the nominal's start": torch.tensor(start_state).expand(args.episodes, 4)}
    for label, start in starts.items():
        tracker.restart()
        result, balance, visited = measured(env, policy, args.episodes, args.seed + 1, start=start)
        print(f"tracked on {args.episodes} noisy real runs from {label} ({time.perf_counter() - clock:.1f} s): "
              f"s_e {100 * result.safe_rate:.2f}% [{100 * result.ci_low:.2f}, {100 * result.ci_high:.2f}], "
              f"J {result.return_mean:.1f}, balanced {100 * balance['balanced_share']:.1f}%, "
              f"min x {float(visited[..., 0].min()):.3f}")
    if args.label_noise or args.distil:
        if args.label_noise:
            policy = distil_with_noise(env, tracker, args.label_noise, args.distil_episodes, args.distil_hidden, args.seed + 2)
        else:
            policy = distil(env, tracker, args.distil, args.distil_episodes, args.distil_hidden, args.seed + 2, args.linear_labels)
        if args.save_policy:
            torch.save(policy.state_dict(), args.save_policy)
        if args.certify:
            certify(env, policy, args.certify, args.truth_runs, args.seed)


if __name__ == "__main__":
    main()
