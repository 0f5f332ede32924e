"""The data-only bound against a known answer, with right and deliberately wrong models.

    python benchmarks/data_only_bound_wrong_model.py

Brownian motion with drift -1 and sigma 1 from x = -1, Su = [0, inf), 100 Euler steps of 0.1 s
(the real system); the truth is the Monte Carlo safe probability of 200,000 real paths. For each
model drift (-1: the right model; -1.5 and -2: models that believe the system safer) a fresh
barrier is fitted on the model (800 steps), and ``sbrl.certificates.data_only_bound`` gives its
c-martingale bound uncorrected (valid for the model only) and corrected by the model-error term
from 200 held-out real runs. Prints each against the truth, with torch.get_num_threads().
"""

from __future__ import annotations

import math
import time

import torch
from tensordict.nn import TensorDictModule

from sbrl.certificates import data_only_bound
from sbrl.envs import Box, NormReward, Point, SafetySpec, SDEModelEnv
from sbrl.modules import BrownianMotionWithDrift, SoftBarrier
from sbrl.objectives import BarrierLoss
from sbrl.trainers.barrier_phase import fit_barrier


def runs(env, policy, episodes: int, seed: int):
    env.rng.manual_seed(seed)
    with torch.no_grad():
        return env.imagine(policy, env.safety_spec.sample_initial(episodes, env.rng), env.horizon)


def main() -> None:
    start = time.perf_counter()
    spec = SafetySpec(1, Point([-1.0]), Box([0.0], [math.inf], sample_high=[1.0]), Box([-4.0], [1.0]), NormReward((0,)))
    kwargs = dict(dt=0.1, horizon=100, batch_size=None)
    policy = TensorDictModule(lambda obs: torch.zeros_like(obs), in_keys=["observation"], out_keys=["action"])
    real = SDEModelEnv(BrownianMotionWithDrift(-1.0, 1.0), spec, [-1.0], [1.0], seed=1, **kwargs)
    truth = 1.0 - float((runs(real, policy, 200_000, seed=2).get(("next", "cost")).squeeze(-1).amax(-1) > 0).float().mean())
    held_out = runs(real, policy, 200, seed=3)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}; true safe probability {truth:.4f} (200,000 paths)")
    print("| model drift | uncorrected | corrected (data-only) | eps per step | c | eta | lam_u |")
    print("|---|---|---|---|---|---|---|")
    for mu in (-1.0, -1.5, -2.0):
        torch.manual_seed(0)
        model = SDEModelEnv(BrownianMotionWithDrift(mu, 1.0), spec, [-1.0], [1.0], seed=0, **kwargs)
        barrier = SoftBarrier.from_spec(spec)
        generator = torch.Generator().manual_seed(0)
        fit_barrier(BarrierLoss(barrier, model, policy, seed=0), lambda step: spec.sample_state_space(256, generator), steps=800)
        r = data_only_bound(model, policy, barrier, held_out, seed=0)
        verdict = lambda b: "valid" if b <= truth else "FALSE"  # noqa: E731
        print(f"| {mu} | {r.uncorrected:.4f} ({verdict(r.uncorrected)}) | {r.bound:.4f} ({verdict(r.bound)}) | "
              f"{r.model_error['epsilon']:.2e} | {r.c:.2e} | {r.eta:.4f} | {r.lam_u:.4f} |", flush=True)
    print(f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
