"""State-steps per second of the batched TorchRL envs vs the same physics stepped through Gymnasium.

Run on a quiet machine: ``python benchmarks/env_throughput.py``. For each system it prints the
throughput of ``env.rollout`` (full TorchRL path: policy, step, step_mdp, stacking) at batch sizes
1, 1024 and 16384, of a Python loop over the Gymnasium registration (what the peers use), and the
ratio between the batch-16384 and the Gymnasium figures, all measured in this one run.
Target: >= 1e6 state-steps/s for the 13-state systems at batch 16384.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np
import torch
from tensordict.nn import TensorDictModule

import sbrl  # noqa: F401  (registers the Gymnasium ids)
from sbrl.envs import GYM_IDS, SYSTEMS, make


def midpoint_policy(env):
    mid = 0.5 * (env.system.action_low + env.system.action_high)
    return TensorDictModule(lambda obs: mid.expand(*obs.shape[:-1], -1), in_keys=["observation"], out_keys=["action"])


def batched_rate(name: str, batch: int, min_seconds: float) -> float:
    env = make(name, batch_size=batch, seed=0)
    policy = midpoint_policy(env)
    steps = env.horizon
    with torch.no_grad():
        env.rollout(steps, policy, break_when_any_done=False)  # warm-up
        done_steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < min_seconds:
            env.rollout(steps, policy, break_when_any_done=False)
            done_steps += steps
        elapsed = time.perf_counter() - start
    return done_steps * batch / elapsed


def gym_rate(name: str, min_seconds: float) -> float:
    env = gymnasium.make(GYM_IDS[name])
    action = 0.5 * (env.action_space.low + env.action_space.high)
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_seconds:
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="env throughput")
    parser.add_argument("--seconds", type=float, default=1.5, help="minimum timing window per figure")
    parser.add_argument("--systems", nargs="*", default=list(SYSTEMS))
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}")
    print(f"{'system':<10} {'batch 1':>12} {'batch 1024':>12} {'batch 16384':>12} {'gymnasium':>12} {'16384/gym':>10}  (state-steps/s)")
    for name in args.systems:
        rates = [batched_rate(name, b, args.seconds) for b in (1, 1024, 16384)]
        g = gym_rate(name, args.seconds)
        print(f"{name:<10} " + " ".join(f"{r:>12.3g}" for r in rates) + f" {g:>12.3g} {rates[-1] / g:>10.0f}x")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
