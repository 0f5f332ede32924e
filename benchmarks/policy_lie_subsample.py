"""Seconds per policy step of sbrl-train's sde2d loop: the supermartingale term at every imagined state against a subsample.

One step of :class:`~sbrl.objectives.SoftBarrierPolicyLoss` (forward, backward, Adam) at the
loop's sde2d sizes: 64 rollouts of 100 steps from S0 (6,400 imagined states), E[B(s') | s] by 16
quadrature nodes, ``eta_penalty=log, eta_weight=0.3`` (``conf/algo/soft_barrier.yaml``). The
variants take turns step by step, so a slower stretch of the machine slows all of them alike; the
ratio is each against ``lie_states=None`` (every state). Run on a quiet machine:

    python benchmarks/policy_lie_subsample.py [--steps 20] [--lie-states 2048 1024 512]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from sbrl.envs import SDEModelEnv, make
from sbrl.modules import DeterministicPolicy, GaussianExpectation, NeuralSDE, SoftBarrier
from sbrl.objectives import SoftBarrierPolicyLoss
from sbrl.objectives.common import total_loss

ROLLOUTS = 64


def make_step(lie_states: int | None):
    """One policy step with its own copy of the networks (seeded alike), as a closure."""
    torch.manual_seed(0)
    real = make("sde2d", seed=0)
    model = SDEModelEnv.from_env(real, NeuralSDE(2, 1), batch_size=None, seed=0)
    policy = DeterministicPolicy.from_env(real)
    barrier = SoftBarrier.from_spec(real.safety_spec)
    loss = SoftBarrierPolicyLoss(
        policy, barrier, model, eta_weight=0.3, eta_penalty="log", lie_states=lie_states, expectation=GaussianExpectation(max_points=16)
    )
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)

    def step():
        start = real.safety_spec.sample_initial(ROLLOUTS, model.rng)
        out = loss(TensorDict({"observation": start}, [ROLLOUTS]))
        optimizer.zero_grad()
        total_loss(out).backward()
        optimizer.step()

    return step


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20, help="timed steps per variant (after 2 warm-up steps)")
    parser.add_argument("--lie-states", type=int, nargs="+", default=[2048, 1024, 512])
    args = parser.parse_args(argv)
    variants = {None: make_step(None), **{k: make_step(k) for k in args.lie_states}}
    times = {k: [] for k in variants}
    for _ in range(2):
        for step in variants.values():
            step()
    for _ in range(args.steps):
        for k, step in variants.items():
            t0 = time.perf_counter()
            step()
            times[k].append(time.perf_counter() - t0)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}")
    print(f"sde2d policy step: {ROLLOUTS} rollouts x 100 steps = 6400 imagined states, 16 nodes; median of {args.steps}")
    base = statistics.median(times[None])
    print(f"{'lie_states':>10} {'s/step':>8} {'vs all':>7}")
    for k, values in times.items():
        median = statistics.median(values)
        print(f"{'all' if k is None else k:>10} {median:>8.3f} {median / base:>6.2f}x")


if __name__ == "__main__":
    main()
