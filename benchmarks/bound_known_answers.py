"""The evaluator's bounds against known answers: fixed linear sde2d policies whose safe probability Monte Carlo measures.

    python benchmarks/bound_known_answers.py                  # 200,000 paths per policy, then the bounds
    python benchmarks/bound_known_answers.py --paths 50000 --steps 2000

For each policy u = -k1 s1 - k2 s2 (clipped to the action bounds): the true safe probability from
--paths real runs (noise on, full horizon), then practical_lower_bound with the known model
(KnownModelEnv: the system's own step, so Delta is 0), a fresh SoftBarrier.from_spec and
sbrl-train's bound settings (pinned to 1 on Su, fixed lie weight 10, --steps retraining steps,
200 imagined rollouts, the retraining's rate annealed). Beside it, a second fresh barrier trained the same way on the plain Su gives
the data-only bound (sbrl.certificates.data_only_bound, eps from 200 held-out real runs) and the
grid check on a 201 x 201 grid of S. Last, the barrier synthesised on a grid by value iteration
(sbrl.certificates.grid_lower_bound: spacing 0.005 over the box of the policy's runs, 0.01 or 0.02
where that grid would pass 600,000 nodes) and its c-martingale bound. It prints each bound with its
validity against the truth (a bound above the truth is a false certificate), Ville's condition, the
vacuous flags, the grid's largest increase and the times.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import TensorDictModule

from sbrl.control import LinearFeedback
from sbrl.envs import KnownModelEnv, make
from sbrl.certificates import GridTooLarge, data_only_bound, grid_check, grid_lower_bound
from sbrl.evaluation import practical_lower_bound, rollout_policy
from sbrl.modules import GaussianExpectation, SoftBarrier
from sbrl.objectives import BarrierLoss
from sbrl.trainers.barrier_phase import fit_barrier, visited_state_sampler

POLICIES = {
    "near 0.999": (7.27, 8.25), "near 0.95": (6.5, 7.0), "unsafe": (8.58, 4.59),
    # the three of tests/test_known_answer_bounds.py: low gains, so the runs reach Su late (on a slow
    # orbit, near step 90), early (clipping Su's corner between steps 11 and 30) or almost always
    "near 0.9998, slow orbit": (1.0, 0.0), "near 0.95, corner": (1.0, 2.0), "unsafe, low gain": (1.0, 1.0),
}


def true_safe_probability(env, policy, paths: int, seed: int, chunk: int = 50_000) -> float:
    safe = 0
    for k, start in enumerate(range(0, paths, chunk)):
        n = min(chunk, paths - start)
        td = rollout_policy(env, policy, n, seed=seed + k)
        safe += int((td.get(("next", "cost")).squeeze(-1).amax(-1) == 0).sum())
    return safe / paths


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paths", type=int, default=200_000)
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}, {args.paths} paths, {args.steps} retraining steps")
    print("| policy | gains | true safe probability | practical | Ville | c-martingale | c | unseen | vacuous | data-only | grid: largest increase, holds | seconds "
          "| grid barrier: c-martingale (eta, c, nodes, converged) | seconds |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    env = make("sde2d")
    system = env.system
    for label, (k1, k2) in POLICIES.items():
        policy = TensorDictModule(LinearFeedback([[k1, k2]], [0.0, 0.0], [0.0], system.action_low, system.action_high), ["observation"], ["action"])
        truth = true_safe_probability(env, policy, args.paths, seed=100)
        torch.manual_seed(0)
        start = time.perf_counter()
        bound = practical_lower_bound(
            env, KnownModelEnv.from_env(env, batch_size=None, seed=0), policy, SoftBarrier.from_spec(env.safety_spec),
            steps=args.steps, safe_rate=truth, pin_unsafe=True, loss_kwargs={"lie_weight": 10.0, "adaptive_lie_weight": False},
        )
        model = KnownModelEnv.from_env(env, batch_size=None, seed=0)
        barrier = SoftBarrier.from_spec(env.safety_spec, pin_unsafe=True)
        loss = BarrierLoss(barrier, model, policy, lie_weight=10.0, adaptive_lie_weight=False, seed=0)
        fit_barrier(loss, visited_state_sampler(model, policy, 1024, state_space_share=0.25), args.steps, lr_schedule="cosine")
        data_only = data_only_bound(model, policy, barrier, rollout_policy(env, policy, 200, seed=7), seed=0)
        grid = grid_check(model, policy, barrier, per_side=201)
        seconds = time.perf_counter() - start
        start = time.perf_counter()
        for fine in (0.005, 0.01, 0.02):
            try:
                synthesised = grid_lower_bound(env, KnownModelEnv.from_env(env, batch_size=None, seed=0), policy, fine_spacing=fine,
                                               expectation=GaussianExpectation(max_points=16), safe_rate=truth)
                break
            except GridTooLarge:  # more nodes than the default max_nodes: a coarser grid where the runs go
                continue
        grid_seconds = time.perf_counter() - start
        made = synthesised.synthesis

        def shown(name):
            value = getattr(bound, name)
            if value is None:
                return "null"
            return f"{value:.4f} ({'valid' if bound.valid[name] else 'FALSE'})"

        vacuous = "; ".join(f"{k}: {v}" for k, v in bound.vacuous.items() if v) or "-"
        print(f"| {label} | {k1}, {k2} | {truth:.5f} | {shown('practical')} | {shown('ville')} | {shown('c_martingale')} | "
              f"{bound.c:.3g} | {bound.unseen:.3g} | {vacuous} | {data_only.bound:.4f} ({'valid' if data_only.bound <= truth else 'FALSE'}) | "
              f"{grid.increase_max_grid:.3g}, {'holds' if grid.holds['supermartingale'] else 'fails'} | {seconds:.0f} | "
              f"{synthesised.c_martingale:.4f} ({'valid' if synthesised.c_martingale <= truth else 'FALSE'}; {synthesised.eta:.3g}, "
              f"{synthesised.c:.2g}, {made['nodes']} at {fine}, {'yes' if made['converged'] else 'no'}) | {grid_seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
