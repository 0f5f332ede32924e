"""A run's model phase replayed on its own real batches: the next batch's gap, per frame and per fit seed.

    python benchmarks/next_batch_gap.py outputs/2026-12-24/10-00-00                  # a sbrl-train run directory
    python benchmarks/next_batch_gap.py RUN --batches 3 4 8 12 20 --steps 1500 --frames both
    python benchmarks/next_batch_gap.py RUN --fit warm --batches 10 --seeds 0 1 --frames body

The loop's ``model/heldout_nll_gap`` scores each new real batch under the model fitted on the
batches before it; where the policy has just moved, that is how far the model generalises. This
replays a finished run's real data (its checkpoint's replay buffer, in collection order; the
config is the run's command line, ``.hydra/overrides.yaml``, composed with today's defaults) through
fresh models (the run's networks, data rule, normalisation and early stopping) and scores each batch
exactly as the loop does (``SoftBarrierStepper.heldout_scores``). Two ways to fit (``--fit``):

* ``scratch``: for each ``k`` of ``--batches``, a fresh model fitted on batches ``0..k-1`` (at most
  ``--steps`` Adam steps at ``algo.loop.model_lr``), then batch ``k`` scored: how well the data so far
  can predict the next batch, without the run's history of fits.
* ``warm``: the loop's model phase itself, batch by batch (its first fit on the first iteration's
  batches, ``algo.init_random_batches`` of them, then score and ``algo.loop``'s warm-started fit for
  every later batch up to the largest of ``--batches``), once per fit seed of ``--seeds``: with the
  data fixed, the spread between seeds is where one fit happens to end, so a rise of the run's series
  that a replay does not show is the fit's noise, not the policy's move.

``--frames`` picks the model's frame: ``state`` (``algo.networks.model_body_frame=false``), ``body``
(true), ``invariant`` (also ``algo.networks.model_frame_invariant=true``), ``both`` (state and body)
or ``all``; several names run side by side on the same data and seeds (``--frames body invariant``). Nothing of the run is written.

It prints, per batch, frame and seed, the gap to the true density on the noisy coordinates (nats,
with its standard error clustered by episode), the NLL, its noise-free coordinates' share and of that the
attitude's (q) and the rates' (w), the fit's steps and the run's own logged gap
at that batch, then the rises of each warm series, with torch.get_num_threads(). No real env step is
taken: the batches are the run's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from finished_run import compose_run, learned_soft_barrier_run, rises
from sbrl.train import build_run
from sbrl.trainers.trainer_state import log_history

# each frame's model overrides; --frames picks one, or several side by side
FRAME_OVERRIDES = {
    "state": ["algo.networks.model_body_frame=false", "algo.networks.model_frame_invariant=false"],
    "body": ["algo.networks.model_body_frame=true", "algo.networks.model_frame_invariant=false"],
    "invariant": ["algo.networks.model_body_frame=true", "algo.networks.model_frame_invariant=true"],
}
FRAMES = {**{name: [name] for name in FRAME_OVERRIDES}, "both": ["state", "body"], "all": list(FRAME_OVERRIDES)}


def main() -> None:
    parser = argparse.ArgumentParser(description="a run's model phase replayed on its real batches")
    parser.add_argument("run_dir", type=Path, help="a sbrl-train run directory (soft barrier, learned model, rocket or quadrotor) holding its checkpoint")
    parser.add_argument("--batches", type=int, nargs="+", default=[3, 4, 5, 7, 8, 10, 14, 20],
                        help="scratch: the batches k to score (fitted on 0..k-1); warm: scored up to the largest")
    parser.add_argument("--fit", choices=("scratch", "warm"), default="scratch", help="a fresh fit per batch, or the loop's warm-started fits (default scratch)")
    parser.add_argument("--steps", type=int, default=1500, help="scratch: at most this many model steps per fit (default 1500); warm: algo.loop.model_steps")
    parser.add_argument("--frames", choices=sorted(FRAMES), nargs="+", default=["both"], help="the model's frames, side by side (default both: state and body)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="fit seeds (default 0)")
    parser.add_argument("--override", nargs="*", default=[], help="extra config overrides for the replayed model phase (e.g. algo.loop.model_steps=1000)")
    args = parser.parse_args()
    if args.steps < 1:
        parser.error(f"--steps={args.steps} is invalid: expected at least 1.")
    overrides, cfg = learned_soft_barrier_run(parser, args.run_dir)
    torch.set_num_threads(int(cfg.threads))
    run, _ = build_run(cfg, args.run_dir)                     # restores the checkpoint: its replay buffer and log
    data = run.trainer.optimization_stepper.replay_buffer[:]
    frames, envs = run.frames_per_batch, run.real_env.batch_size[0]
    logged = log_history(run.trainer).get("model/heldout_nll_gap", [])
    available = data.shape[0] // frames
    first = max(int(cfg.algo.init_random_batches), 1)          # the batches of the loop's first iteration
    low = first if args.fit == "warm" else 1
    bad = [k for k in args.batches if not low <= k < available]
    if bad:
        parser.error(f"--batches {bad} are out of range: the run holds batches 0..{available - 1}, and the first "
                     f"scored batch is {low} ({args.fit} fits).")
    batches = list(range(first, max(args.batches) + 1)) if args.fit == "warm" else args.batches
    frame_keys = tuple({o.split("=")[0] + "=" for frame in FRAME_OVERRIDES.values() for o in frame})
    kept = [o for o in overrides if not o.startswith(frame_keys)] + list(args.override)
    print(f"{args.run_dir}: {cfg.env.real.name}, seed {cfg.seed}; {available} batches of {frames:,} real transitions; "
          f"{args.fit} fits ({'at most ' + str(args.steps) + ' steps' if args.fit == 'scratch' else 'the loop' + chr(39) + 's'}), "
          f"seeds {args.seeds}, overrides {args.override}; torch threads {torch.get_num_threads()}")
    print("| batch k | frame | fit seed | gap to the true density | its standard error | NLL | NLL, noise-free coordinates | of it q | of it w | fit steps | the run's logged gap |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")

    def reference(k: int) -> str:
        index = k - first + 1                                  # the log's entry 1 is the first iteration after the first
        return f"{logged[index]:.3f}" if 1 <= index < len(logged) else ""

    def fresh_stepper(frame: str, scratch: Path):
        fresh, _ = build_run(compose_run([*kept, *FRAME_OVERRIDES[frame]]), scratch)
        return fresh.trainer.optimization_stepper

    start, series = time.perf_counter(), {}
    with tempfile.TemporaryDirectory() as scratch:
        for frame in dict.fromkeys(f for name in args.frames for f in FRAMES[name]):
            for seed in args.seeds:
                if args.fit == "warm":
                    stepper = fresh_stepper(frame, Path(scratch) / f"warm_{frame}_{seed}")
                    stepper.replay_buffer = buffer = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
                    buffer.extend(data[: first * frames])
                    torch.manual_seed(seed)
                    stepper._fit_model(0)
                for k in batches:
                    batch = data[k * frames : (k + 1) * frames]
                    if args.fit == "scratch":
                        stepper = fresh_stepper(frame, Path(scratch) / f"{k}_{frame}_{seed}")
                        stepper.replay_buffer = ReplayBuffer(storage=LazyTensorStorage(k * frames))
                        stepper.replay_buffer.extend(data[: k * frames])
                        torch.manual_seed(seed * 100_003 + k)
                        fit = stepper.fit_model(args.steps, int(cfg.algo.loop.model_batch_size), lr=float(cfg.algo.loop.model_lr))
                    score = stepper.heldout_scores(batch.reshape(envs, -1), coordinates=True)
                    per = score["heldout_nll_coordinates"]
                    if args.fit == "warm":
                        buffer.extend(batch)
                        fit = stepper._fit_model(frames)
                    series.setdefault((frame, seed), []).append(score["heldout_nll_gap"])
                    print(f"| {k} | {frame} | {seed} | {score['heldout_nll_gap']:.3f} | {score['heldout_nll_gap_stderr']:.3f} "
                          f"| {score['heldout_nll']:.2f} | {score['heldout_nll_noise_free']:.2f} | {sum(per[6:10]):.2f} | {sum(per[10:13]):.2f} "
                          f"| {len(fit.nll)} | {reference(k)} |", flush=True)
    if args.fit == "warm":
        for (frame, seed), gaps in series.items():
            up = rises(gaps)
            print(f"{frame} frame, fit seed {seed}: gap {gaps[0]:.2f} -> {gaps[-1]:.2f}, {len(up)} rises of {len(gaps) - 1} steps, "
                  f"largest {max(up, default=0.0):.2f} nats")
    print(f"0 real env steps (the run's batches replayed); {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
