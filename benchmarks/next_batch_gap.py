"""How well a model fitted on a run's first real batches predicts the next one, with and without the body frame.

    python benchmarks/next_batch_gap.py outputs/2026-12-24/10-00-00                  # a sbrl-train run directory
    python benchmarks/next_batch_gap.py RUN --batches 3 4 8 12 20 --steps 1500 --frames both

The loop's ``model/heldout_nll_gap`` scores each new real batch under the model fitted on the
batches before it; where the policy has just moved, that is how far the model generalises. This
replays a finished run's real data (its checkpoint's replay buffer, in collection order; the
config is the run's command line, ``.hydra/overrides.yaml``, composed with today's defaults) and,
for each ``k`` of ``--batches``, fits a fresh model (the run's networks, data rule, normalisation
and early stopping; seeded; at most ``--steps`` Adam steps at ``algo.loop.model_lr``) on batches
``0..k-1`` and scores batch ``k`` exactly as the loop does (``SoftBarrierStepper.heldout_scores``).
``--frames`` picks the model's frame: ``state`` (``algo.networks.model_body_frame=false``),
``body`` (true) or ``both``, side by side on the same data and seeds. Nothing of the run is written.

It prints, per batch and frame, the gap to the true density on the noisy coordinates (nats, with
its standard error clustered by episode), the NLL, the fit's steps and time, and the run's own
logged gap at that batch (its model was warm-started over the run, so it is a reference, not the
same measurement), with torch.get_num_threads(). No real env step is taken: the batches are the run's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.train import CONFIG_DIR, build_run
from sbrl.trainers.trainer_state import log_history

FRAMES = {"state": ["false"], "body": ["true"], "both": ["false", "true"]}


def compose_run(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=overrides)


def main() -> None:
    parser = argparse.ArgumentParser(description="the next real batch's gap under a model fitted on a run's earlier batches")
    parser.add_argument("run_dir", type=Path, help="a sbrl-train run directory (soft barrier, learned model, rocket or quadrotor) holding its checkpoint")
    parser.add_argument("--batches", type=int, nargs="+", default=[3, 4, 5, 7, 8, 10, 14, 20], help="the batches k to score (fitted on 0..k-1)")
    parser.add_argument("--steps", type=int, default=1500, help="at most this many model steps per fit (early stopping may end it sooner; default 1500)")
    parser.add_argument("--frames", choices=sorted(FRAMES), default="both", help="the model's frame (default both)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the fits (default 0)")
    args = parser.parse_args()
    overrides_file = args.run_dir / ".hydra" / "overrides.yaml"
    if not overrides_file.is_file():
        parser.error(f"{args.run_dir} holds no .hydra/overrides.yaml: pass the directory sbrl-train wrote (hydra.run.dir).")
    if args.steps < 1:
        parser.error(f"--steps={args.steps} is invalid: expected at least 1.")
    overrides = [o for o in OmegaConf.load(overrides_file) if not o.startswith("algo.networks.model_body_frame=")]
    cfg = compose_run(overrides)
    if cfg.algo.name != "soft_barrier" or cfg.algo.model != "learned":
        parser.error(f"{args.run_dir} is a {cfg.algo.name} run (model: {cfg.algo.get('model')}): this needs a soft-barrier run "
                     "with a learned model (algo.model=learned).")
    if not (args.run_dir / cfg.checkpoint.file).is_file():
        parser.error(f"{args.run_dir} holds no checkpoint ({cfg.checkpoint.file}); run or resume sbrl-train there first.")
    torch.set_num_threads(int(cfg.threads))
    run, _ = build_run(cfg, args.run_dir)                     # restores the checkpoint: its replay buffer and log
    data = run.trainer.optimization_stepper.replay_buffer[:]
    frames, envs = run.frames_per_batch, run.real_env.batch_size[0]
    logged = log_history(run.trainer).get("model/heldout_nll_gap", [])
    available = data.shape[0] // frames
    bad = [k for k in args.batches if not 1 <= k < available]
    if bad:
        parser.error(f"--batches {bad} are out of range: the run holds batches 0..{available - 1}, and k >= 1 needs one before it.")
    first_policy = available - len(logged) + 1 if logged else None   # the log's entry 1 is the first policy batch
    print(f"{args.run_dir}: {cfg.env.real.name}, seed {cfg.seed}; {available} batches of {frames:,} real transitions; "
          f"fits of at most {args.steps} steps, seed {args.seed}; torch threads {torch.get_num_threads()}")
    print("| batch k | frame | gap to the true density | its standard error | NLL | fit steps | fit time (s) | the run's logged gap |")
    print("|---|---|---|---|---|---|---|---|")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        for k in args.batches:
            for body in FRAMES[args.frames]:
                fresh, _ = build_run(compose_run([*overrides, f"algo.networks.model_body_frame={body}"]), Path(scratch) / f"{k}_{body}")
                stepper = fresh.trainer.optimization_stepper
                buffer = ReplayBuffer(storage=LazyTensorStorage(k * frames))
                buffer.extend(data[: k * frames])
                stepper.replay_buffer = buffer
                torch.manual_seed(args.seed * 100_003 + k)
                t = time.perf_counter()
                fit = stepper.fit_model(args.steps, int(cfg.algo.loop.model_batch_size), lr=float(cfg.algo.loop.model_lr))
                seconds = time.perf_counter() - t
                score = stepper.heldout_scores(data[k * frames : (k + 1) * frames].reshape(envs, -1))
                index = None if first_policy is None else k - first_policy + 1
                reference = f"{logged[index]:.3f}" if index is not None and 1 <= index < len(logged) else ""
                print(f"| {k} | {'body' if body == 'true' else 'state'} | {score['heldout_nll_gap']:.3f} | {score['heldout_nll_gap_stderr']:.3f} "
                      f"| {score['heldout_nll']:.2f} | {len(fit.nll)} | {seconds:.0f} | {reference} |", flush=True)
    print(f"0 real env steps (the run's batches replayed); {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
