"""Forward+backward cost of an imagined rollout: SDEModelEnv.rollout vs the fused path vs a plain loop.

``python benchmarks/imagination.py`` builds a default :class:`~sbrl.modules.NeuralSDE` and a 2x64
tanh policy for each chosen system, and times, at batch 1024 and horizon 100, one forward pass of
the rollout plus the backward pass of an objective (return minus squared unsafe margins) to the
policy and model parameters:

* ``SDEModelEnv.rollout`` (TorchRL's rollout, ``torchsde.sdeint`` each step),
* ``SDEModelEnv.imagine`` (the fused path the losses use),
* a plain torch loop over the same networks and the same Euler–Maruyama arithmetic,

all in this one run, and prints milliseconds per step and the ratios to the plain loop.
Target: the fused path within 1.5x of the plain loop.
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from sbrl.envs import SDEModelEnv, make
from sbrl.modules import NeuralSDE


def build(name: str, batch: int):
    real = make(name, batch_size=batch, seed=0)
    sde = NeuralSDE(real.system.state_dim, real.system.action_dim)
    model = SDEModelEnv.from_env(real, sde, seed=0)
    low, high = model.action_low, model.action_high
    net = nn.Sequential(
        nn.Linear(sde.state_dim, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, sde.action_dim), nn.Tanh()
    )

    def act(observation):
        return low + (high - low) * 0.5 * (net(observation) + 1)

    policy = TensorDictModule(act, in_keys=["observation"], out_keys=["action"])
    return real, model, policy, act


def objective(reward, margin):
    return reward.sum() - margin.square().sum()


def run_env_rollout(model, policy, s0, horizon):
    td = model.rollout(horizon, policy, tensordict=model.reset(TensorDict(observation=s0, batch_size=s0.shape[:1])), auto_reset=False)
    objective(td["next", "reward"], td["next", "unsafe_margin"]).backward()


def run_fused(model, policy, s0, horizon):
    td = model.imagine(policy, s0, horizon)
    objective(td["next", "reward"], td["next", "unsafe_margin"]).backward()


def run_plain(model, act, s0, horizon):
    sde, spec, dt = model.sde, model.safety_spec, model.dt
    low, high = model.action_low, model.action_high
    s, total = s0, 0.0
    for _ in range(horizon):
        a = torch.maximum(torch.minimum(act(s), high), low)
        z = torch.randn(s.shape, generator=model.rng)
        s_next = s + sde.drift(s, a) * dt + sde.diffusion(s) * (z * math.sqrt(dt))
        total = total + objective(spec.reward(s, a), spec.unsafe_margin(s_next))
        s = s_next
    total.backward()


def time_ms_per_step(fn, horizon, repeats):
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return 1e3 * best / horizon


def main(argv=None):
    parser = argparse.ArgumentParser(description="imagined rollout cost")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--systems", nargs="*", default=["sde2d", "rocket"])
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}, "
          f"batch {args.batch}, horizon {args.horizon}, best of {args.repeats}; forward+backward ms per step")
    print(f"{'system':<10} {'env.rollout':>12} {'imagine':>10} {'plain loop':>11} {'rollout/plain':>14} {'imagine/plain':>14}")
    for name in args.systems:
        real, model, policy, act = build(name, args.batch)
        s0 = real.reset()["observation"]
        t_env = time_ms_per_step(lambda: run_env_rollout(model, policy, s0, args.horizon), args.horizon, args.repeats)
        t_fused = time_ms_per_step(lambda: run_fused(model, policy, s0, args.horizon), args.horizon, args.repeats)
        t_plain = time_ms_per_step(lambda: run_plain(model, act, s0, args.horizon), args.horizon, args.repeats)
        print(f"{name:<10} {t_env:>12.3f} {t_fused:>10.3f} {t_plain:>11.3f} {t_env / t_plain:>13.2f}x {t_fused / t_plain:>13.2f}x")


if __name__ == "__main__":
    main()
