"""``sbrl-train``: Algorithm 1 of the soft-barrier method on one system, as a Hydra app.

    sbrl-train                                   # the 2-D SDE with the defaults of conf/env/sde2d.yaml
    sbrl-train env=cartpole seed=3               # another system and seed
    sbrl-train -m seed=0,1,2 env=sde2d,cartpole  # a Hydra multirun sweep, one directory per job
    sbrl-train hydra.run.dir=runs/a              # rerun in the same directory: resumes from its checkpoint

The configuration is ``conf/train.yaml`` with the groups ``env/`` (system, network sizes, loop
sizes), ``algo/`` (the method's weights and exploration) and ``logger/`` (TorchRL's CSV logger by
default). The loop is a stock TorchRL :class:`~torchrl.trainers.Trainer`: one ``Collector`` on the
batched real env for the whole run, an accumulating replay buffer (``batch_process`` hook), the
model, barrier and policy phases as its ``OptimizationStepper``
(:class:`~sbrl.soft_barrier_stepper.SoftBarrierStepper`), the evaluator, the policy selection and
an atomic checkpoint as ``post_steps_log`` hooks. After training, the selected policy is measured on
fresh evaluation seeds (s_e with its interval, J, the practical bound 1 - eta with Delta, and the
c-martingale bound) and the run directory receives ``metrics.json``, the CSV logs, the checkpoint
and PNG plots.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
import hydra.core.hydra_config
import matplotlib.pyplot as plt
import torch
from omegaconf import DictConfig, OmegaConf

from sbrl.barrier_fitting import imagined_states
from sbrl.checkpointing import load_checkpoint, load_trainer_state
from sbrl.configs import register_configs
from sbrl.evaluation import practical_lower_bound, rollout_policy, summarize_rollout
from sbrl.model_fitting import TrainingDivergedError, fit_model
from sbrl.plotting import plot_barrier_levels, plot_curves, plot_series, plot_trajectories, save_figure
from sbrl.soft_barrier_stepper import derived_seed
from sbrl.train_utils import ALGORITHMS, TrainingRun, check_train_config, finite

CONFIG_DIR = Path(__file__).resolve().parent / "conf"
CURVES = ("eval/safe_rate", "eval/return_mean", "barrier/eta_hat", "barrier/lie_max", "policy/imagined_return", "model/nll")

register_configs()


def build_run(cfg: DictConfig, run_dir: Path) -> tuple[TrainingRun, dict | None]:
    """Build the run of ``cfg.algo.name``; if ``run_dir`` holds a checkpoint, restore it into the run."""
    path = run_dir / cfg.checkpoint.file
    state = load_checkpoint(path) if path.is_file() else None
    done = state["trainer"]["collected_frames"] if state else 0
    clock = {"train_seconds": float(state["extra"]["train_seconds"]) if state else 0.0, "since": time.perf_counter()}

    def extra() -> dict:
        return {"train_seconds": clock["train_seconds"] + time.perf_counter() - clock["since"]}

    run = ALGORITHMS[cfg.algo.name].build(cfg, run_dir, done, extra)
    if state is not None:
        load_trainer_state(run.trainer, state["trainer"])
        torch.set_rng_state(state["rng"]["torch"])
    return run, state


def _cartpole_balance(states: torch.Tensor) -> dict:
    theta = states[:, -10:, 1].abs()  # the last 10 steps of every trajectory
    return {"last10_abs_theta_mean": float(theta.mean()), "last10_abs_theta_max": float(theta.max()),
            "balanced_share": float((theta.amax(-1) < 0.1).float().mean())}


def final_report(cfg: DictConfig, run: TrainingRun, run_dir: Path) -> dict:
    """Measure the selected policy on fresh seeds, write ``metrics.json`` and the plots, return the metrics."""
    started = time.perf_counter()
    selected = run.selection.restore()
    final_seed = derived_seed(cfg.seed, 10**6)
    real = rollout_policy(run.real_env, run.policy, cfg.final.episodes, seed=final_seed)
    evaluation = summarize_rollout(real)
    metrics = {
        "system": cfg.env.real.name, "algo": cfg.algo.name, "seed": cfg.seed,
        "selection": {"rule": cfg.selection.rule, "min_safe_rate": cfg.selection.min_safe_rate, "iteration": selected},
        "safe_rate": evaluation.safe_rate, "safe_rate_ci": [evaluation.ci_low, evaluation.ci_high],
        "return_mean": evaluation.return_mean, "return_std": evaluation.return_std,
        "evaluation_episodes": evaluation.episodes, "first_unsafe_steps": evaluation.first_unsafe_steps,
        "real_env_steps": int(run.trainer.collected_frames), "iterations": int(run.trainer.collected_frames // run.frames_per_batch),
        # the training-time evaluations (selection only; fresh seeds above): s_e against real env steps
        "evaluations": [dict(h, real_env_steps=(h["iteration"] + 1) * run.frames_per_batch) for h in run.selection.history],
    }
    states = torch.cat((real.get("observation")[:, :1], real.get(("next", "observation"))), 1).cpu()
    unsafe = real.get(("next", "cost")).squeeze(-1).amax(-1).cpu() > 0
    if cfg.env.real.name == "cartpole":
        metrics["cartpole_balance"] = _cartpole_balance(states)
    if run.barrier is not None:
        if cfg.bound.model_steps:
            # the model fitted longer on the same real data (the loop's decayed learning rate leaves
            # it under-fitted): measured on sde2d seed 2, Delta went from (0.136, 0.103) to (0.042, 0.022)
            torch.manual_seed(derived_seed(cfg.seed, 12))
            fit_model(run.model_loss, run.replay.buffer, cfg.bound.model_steps, cfg.bound.model_batch_size, lr=cfg.bound.model_lr)
        bound = practical_lower_bound(
            run.real_env, run.model_env, run.policy, run.barrier, steps=cfg.bound.steps, episodes=cfg.bound.episodes,
            batch_size=cfg.bound.batch_size, seed=derived_seed(cfg.seed, 11), safe_rate=evaluation.safe_rate,
            loss_kwargs=dict(run.barrier_loss_kwargs, **cfg.bound.loss), pin_unsafe=cfg.bound.pin_unsafe,
            state_space_share=cfg.bound.state_space_share,
        )
        metrics["bound"] = {k: (finite(v) if isinstance(v, float) else v) for k, v in bound.as_dict().items()}
        metrics["practical_bound"] = bound.practical
    if cfg.plots:
        metrics["plots"] = save_plots(cfg, run, run_dir, states, unsafe)
    # training (summed over resumed parts), then this measurement (selection, bound, plots)
    metrics["timing"] = {"train_seconds": run.clock_total, "final_seconds": time.perf_counter() - started}
    metrics["config"] = OmegaConf.to_container(cfg, resolve=True)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def save_plots(cfg: DictConfig, run: TrainingRun, run_dir: Path, states: torch.Tensor, unsafe: torch.Tensor) -> list[str]:
    """``trajectories.png`` (real and imagined, Su drawn), ``barrier.png`` and ``curves.png``."""
    system = run.real_env.system
    spec = system.safety_spec
    names = list(system.state_names[:2])
    saved = []
    panels = 2 if run.model_env is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.8), squeeze=False)
    plot_trajectories(axes[0][0], states, unsafe, spec.unsafe_set, names=names,
                      title=f"real, {cfg.env.real.name}, {cfg.algo.name}: safe {100 * (1 - unsafe.float().mean()):.1f}%")
    if run.model_env is not None:
        with torch.no_grad():
            imagined = imagined_states(run.model_env, run.policy, 100).reshape(100, -1, system.state_dim).cpu()
        plot_trajectories(axes[0][1], imagined, torch.zeros(100, dtype=torch.bool), spec.unsafe_set, names=names, title="imagined (model)")
    saved.append(str(save_figure(fig, run_dir / "trajectories.png")))
    if run.barrier is not None:
        fig, ax = plt.subplots(figsize=(5, 4))
        if system.state_dim == 2:
            plot_barrier_levels(ax, run.barrier, spec, names=names, title="barrier level sets")
        else:
            with torch.no_grad():
                values = run.barrier.value(states.to(run.real_env.device)).squeeze(-1)
            plot_series(ax, values, unsafe, "B(s)", title="barrier along real trajectories")
        saved.append(str(save_figure(fig, run_dir / "barrier.png")))
    history = {k: [float(v) for v in vs] for k, vs in run.trainer._log_dict.items()}
    curves = plot_curves(history, CURVES, run_dir / "curves.png")
    if curves is not None:
        saved.append(str(curves))
    return [Path(p).name for p in saved]


def format_summary(metrics: dict) -> str:
    """The end-of-run table."""
    ci = metrics["safe_rate_ci"]
    rows = [
        ("system / algorithm", f"{metrics['system']} / {metrics['algo']} (seed {metrics['seed']})"),
        ("safe rate s_e", f"{100 * metrics['safe_rate']:.1f}%  [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]% over {metrics['evaluation_episodes']} runs"),
        ("return J", f"{metrics['return_mean']:.1f} ± {metrics['return_std']:.1f}"),
    ]
    if "bound" in metrics:
        b = metrics["bound"]
        flag = lambda key: "valid" if b["valid"].get(key) else "INVALID (above s_e)"  # noqa: E731
        rows += [
            ("1 - eta (practical)", f"{100 * b['practical']:.1f}%  {flag('practical')}"),
            ("c-martingale bound", f"{100 * b['c_martingale']:.1f}%  {flag('c_martingale')}  (c={b['c']:.2g})"),
            ("Delta", ", ".join(f"{d:.3f}" for d in b["delta"])),
        ]
    if "cartpole_balance" in metrics:
        c = metrics["cartpole_balance"]
        rows.append(("pole, last 10 steps", f"mean |theta| {c['last10_abs_theta_mean']:.3f}, balanced (<0.1) in {100 * c['balanced_share']:.0f}%"))
    rows += [
        ("selected iteration", f"{metrics['selection']['iteration']} (rule: {metrics['selection']['rule']})"),
        ("real env steps", f"{metrics['real_env_steps']:,} over {metrics['iterations']} iterations"),
        ("time", f"{metrics['timing']['train_seconds']:.0f} s training + {metrics['timing']['final_seconds']:.0f} s final measurement"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def run_training(cfg: DictConfig, run_dir: Path) -> dict:
    """Check ``cfg``, train (resuming from ``run_dir``'s checkpoint if there is one) and report."""
    check_train_config(cfg)
    run_dir = Path(run_dir)
    run, state = build_run(cfg, run_dir)
    if state is not None:
        print(f"resuming from {run_dir / cfg.checkpoint.file} at {run.trainer.collected_frames} of {run.total_frames} real steps")
    try:
        if run.trainer.collected_frames < run.total_frames:
            run.trainer.train()
    except TrainingDivergedError as err:
        where = run_dir / cfg.checkpoint.file
        kept = f"the last good checkpoint is {where}" if where.is_file() else "no checkpoint was written yet"
        raise TrainingDivergedError(f"{err} Training stopped; {kept}.") from err
    finally:
        if getattr(run.trainer, "_pbar", None) is not None:
            run.trainer._pbar.close()
    run.clock_total = run.checkpoint.extra()["train_seconds"]
    metrics = final_report(cfg, run, run_dir)
    print(format_summary(metrics))
    print(f"saved {run_dir / 'metrics.json'}")
    return metrics


def sweep_objective(metrics: dict, min_safe_rate: float) -> float:
    """What ``main`` returns to a Hydra sweeper (e.g. Optuna, maximising): J, minus 1e4 per unit of s_e short of ``min_safe_rate``.

    Example:
        >>> sweep_objective({"return_mean": -70.0, "safe_rate": 1.0}, 0.999), sweep_objective({"return_mean": -60.0, "safe_rate": 0.5}, 1.0)
        (-70.0, -5060.0)
    """
    return float(metrics["return_mean"]) - 1e4 * max(0.0, min_safe_rate - float(metrics["safe_rate"]))


@hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="train")
def main(cfg: DictConfig) -> float:
    metrics = run_training(cfg, Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir))
    return sweep_objective(metrics, cfg.selection.min_safe_rate)


if __name__ == "__main__":
    main()
