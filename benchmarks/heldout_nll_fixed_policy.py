"""The floor of the loop's held-out NLL series: the model phase of a finished run with its policy held fixed.

    python benchmarks/heldout_nll_fixed_policy.py outputs/2026-12-24/10-00-00          # a sbrl-train run directory
    python benchmarks/heldout_nll_fixed_policy.py RUN --batches 20 --seed 1

``model/heldout_nll`` is the NLL of each new real batch under the model before the model is fitted
on it; the world-model issue asks that it not grow while the policy moves. This measures what the
series does when the policy does *not* move: it restores the run from its checkpoint (model,
optimiser, replay buffer, policy; the config is the run's command line, ``.hydra/overrides.yaml``,
composed with today's defaults), then ``--batches`` times collects a fresh batch of the run's
final policy through the loop's own collection policy (its exploration noise included), scores it
exactly as the loop does (``SoftBarrierStepper.heldout_scores``: the step as the model env takes it,
inside the model's region, its standard error clustered by episode) and fits the model on the grown
buffer as the loop's model phase does (``algo.loop``'s steps, rate, data rule, early stopping,
averaging). The policy, barrier and checkpoint are left untouched (nothing is written).

A rise of the series here is the fit's own noise (where one fit of ``model_steps`` steps ends) plus
the batch's, with no distribution shift at all: a rise of the loop's series of that size is what a
fixed policy shows too. It prints each batch's NLL, its standard error and the change, the NLL's
parts (``heldout_scores``' gap to the true density on the noisy coordinates, with its error and
change, and the NLL on the noise-free ones), the rises of the NLL and of the gap (count and
largest), the real env steps collected and the time, with torch.get_num_threads().
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer

from finished_run import learned_soft_barrier_run, rises
from sbrl.train import build_run
from sbrl.trainers.algorithms.common import exploration_policy


def main() -> None:
    parser = argparse.ArgumentParser(description="the held-out NLL series of a run's model phase with its policy fixed")
    parser.add_argument("run_dir", type=Path, help="a sbrl-train run directory (soft barrier, learned model) holding its checkpoint")
    parser.add_argument("--batches", type=int, default=10, help="fresh real batches of the fixed policy (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the batches and the fits (default 0)")
    args = parser.parse_args()
    if args.batches < 2:
        parser.error(f"--batches={args.batches} is invalid: expected at least 2 (a rise needs two batches).")
    _, cfg = learned_soft_barrier_run(parser, args.run_dir)
    torch.set_num_threads(int(cfg.threads))
    run, _ = build_run(cfg, args.run_dir)
    stepper = run.trainer.optimization_stepper
    real = run.real_env
    old = stepper.replay_buffer[:]
    buffer = ReplayBuffer(storage=LazyTensorStorage(old.shape[0] + args.batches * run.frames_per_batch))
    buffer.extend(old)
    stepper.replay_buffer = buffer   # the run's own storage is full; the fits read this one, the checkpoint is not written
    collection = exploration_policy(run.policy, real.action_spec, float(cfg.algo.exploration_std))
    print(f"{args.run_dir}: {cfg.env.real.name}, seed {cfg.seed}; {old.shape[0]:,} replayed transitions; policy fixed; "
          f"{args.batches} batches of {run.frames_per_batch:,} steps; torch threads {torch.get_num_threads()}")
    print("| batch | NLL before its fit | standard error | change | gap to the true density (noisy coordinates) | its standard error "
          "| change | NLL on the noise-free coordinates |")
    print("|---|---|---|---|---|---|---|---|")
    scores, gaps, start = [], [], time.perf_counter()
    for k in range(args.batches):
        real.set_seed(args.seed * 100_003 + k)
        collector = Collector(real, collection, frames_per_batch=run.frames_per_batch, total_frames=run.frames_per_batch)
        try:
            batch = next(iter(collector))
        finally:
            collector.shutdown()
        score = stepper.heldout_scores(batch)
        nll, gap = score["heldout_nll"], score["heldout_nll_gap"]
        change = "" if not scores else f"{nll - scores[-1]:+.2f}"
        gap_change = "" if not gaps else f"{gap - gaps[-1]:+.2f}"
        scores.append(nll)
        gaps.append(gap)
        print(f"| {k} | {nll:.2f} | {score['heldout_nll_stderr']:.3f} | {change} | {gap:.3f} | {score['heldout_nll_gap_stderr']:.3f} "
              f"| {gap_change} | {score['heldout_nll_noise_free']:.2f} |", flush=True)
        buffer.extend(batch.reshape(-1))
        torch.manual_seed(args.seed * 100_003 + k)
        stepper._fit_model(batch.numel())
    for name, series in (("NLL", scores), ("gap", gaps)):
        up = rises(series)
        print(f"{name} rises: {len(up)} of {len(series) - 1} steps, largest {max(up, default=0.0):.2f} nats; "
              f"first {series[0]:.2f}, last {series[-1]:.2f}")
    print(f"{args.batches * run.frames_per_batch:,} real env steps; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
