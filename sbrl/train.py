"""``sbrl-train``: Algorithm 1 of the soft-barrier method on one system, as a Hydra app.

    sbrl-train                                   # the 2-D SDE with the defaults of conf/env/sde2d.yaml
    sbrl-train env=cartpole seed=3               # another system and seed
    sbrl-train -m seed=0,1,2 env=sde2d,cartpole  # a Hydra multirun sweep, one directory per job
    sbrl-train hydra.run.dir=runs/a              # rerun in the same directory: resumes from its checkpoint

The configuration is ``conf/train.yaml`` with the groups ``env/`` (the real env and the run's
real-data budget), ``algo/`` (the method: its weights, loop and network sizes and final
measurement, over the schema in :mod:`sbrl.configs`), ``tuning/`` (a method's settings on one
system) and ``logger/`` (TorchRL's CSV logger by default). Each algorithm of
:mod:`sbrl.trainers.algorithms` builds a stock TorchRL :class:`~torchrl.trainers.Trainer`: one
``Collector`` on the batched real env for the whole run, its ``OptimizationStepper`` (the soft
barrier's model, barrier and policy phases, :class:`~sbrl.trainers.soft_barrier_stepper.SoftBarrierStepper`, or a
baseline's on-policy update), the evaluator, the policy selection and an atomic checkpoint as
``post_steps_log`` hooks. After training, the selected policy is measured on fresh evaluation seeds
(s_e with its interval, J, the system's task metrics, and the algorithm's own: the soft barrier's
practical bound 1 - eta with Delta and the c-martingale bound) and the run directory receives
``metrics.json``, the CSV logs, the checkpoint and PNG plots.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import hydra
import hydra.core.hydra_config
import torch
from omegaconf import DictConfig, OmegaConf

from sbrl.configs import MAKE_ENV, register_configs, system_class
from sbrl.envs.registry import SYSTEMS
from sbrl.evaluation import rollout_policy, summarize_rollout
from sbrl.trainers.algorithms import ALGORITHMS, TrainingRun
from sbrl.trainers.algorithms.common import positive_int
from sbrl.trainers.checkpointing import load_checkpoint, save_atomic
from sbrl.trainers.common import SeedStream, TrainingDivergedError, derived_seed
from sbrl.trainers.selection import SELECTION_RULES
from sbrl.trainers.trainer_state import close_progress_bar, load_trainer_state

CONFIG_DIR = Path(__file__).resolve().parent / "conf"
POLICY_FILE = "policy.pt"  # the selected policy's and the loop barrier's state_dicts (sbrl.runs.load_policy)

register_configs()


def check_train_config(cfg: DictConfig) -> None:
    """Reject impossible values of a ``sbrl-train`` config before anything is built or trained.

    The general sections are checked here, the algorithm's own section by its builder's ``check``.

    Example:
        >>> cfg = OmegaConf.create({"env": {"real": {"name": "pendulum"}}})
        >>> check_train_config(cfg)
        Traceback (most recent call last):
        ...
        ValueError: env.real.name='pendulum' is unknown; choose one of sde2d, cartpole, rocket, quadrotor (env=<name>), or give a system of your own in env.real.system (README: Your own system).
    """
    if OmegaConf.select(cfg, "env.real.name") is None:
        raise ValueError(
            f"env={OmegaConf.select(cfg, 'env._target_', default='this config')} is not an sbrl-train env config (it has no "
            f"env.real.name): choose one of {', '.join(SYSTEMS)} (env=<name>), or write one for a system of "
            "your own (README: Your own system). TorchRL's own env configs in the same group do not train here."
        )
    name, system, factory = cfg.env.real.name, cfg.env.real.get("system"), cfg.env.real.get("_target_", MAKE_ENV)
    if factory != MAKE_ENV and name in SYSTEMS:
        raise ValueError(
            f"env.real.name={name!r} is a built-in system's name, but env.real._target_={factory!r} builds the env: "
            "name your own env differently (env.real.name=<yours>), so that its runs are not counted as the built-in one's."
        )
    if system is None and factory == MAKE_ENV and name not in SYSTEMS:
        raise ValueError(
            f"env.real.name={name!r} is unknown; choose one of {', '.join(SYSTEMS)} (env=<name>), "
            "or give a system of your own in env.real.system (README: Your own system)."
        )
    if system is not None:
        cls = system_class(system)
        if name in SYSTEMS:
            raise ValueError(
                f"env.real.name={name!r} is a built-in system's name, but env.real.system gives {cls.__qualname__}: "
                "name your own system differently, so that its runs are not counted as the built-in one's."
            )
    if not isinstance(cfg.seed, int) or isinstance(cfg.seed, bool) or cfg.seed < 0:
        raise ValueError(f"seed={cfg.seed!r} is invalid: expected an integer >= 0.")
    for key in ("threads", "final.threads"):
        threads = OmegaConf.select(cfg, key)
        if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or threads < 1):
            raise ValueError(f"{key}={threads!r} is invalid: expected an integer >= 1, or null for torch's default.")
    try:
        torch.device(cfg.device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device={cfg.device!r} is invalid: expected a torch device such as 'cpu' or 'cuda:0' ({err}).") from None
    for path in ("env.real.batch_size", "evaluation.every", "evaluation.episodes", "final.episodes", "checkpoint.every"):
        positive_int(path, OmegaConf.select(cfg, path))
    algorithm = ALGORITHMS.get(cfg.algo.name)
    if algorithm is None:
        raise ValueError(f"algo.name={cfg.algo.name!r} is unknown; choose one of {', '.join(ALGORITHMS)} (algo=<name>).")
    where, iterations = algorithm.iterations(cfg)
    positive_int(where, iterations)
    if cfg.evaluation.every > iterations:
        raise ValueError(
            f"evaluation.every={cfg.evaluation.every} is larger than {where}={iterations}: the run would "
            "never be evaluated; lower evaluation.every."
        )
    if cfg.selection.rule not in SELECTION_RULES:
        raise ValueError(f"selection.rule={cfg.selection.rule!r} is unknown; choose one of {SELECTION_RULES}.")
    if not 0 <= cfg.selection.min_safe_rate <= 1:
        raise ValueError(f"selection.min_safe_rate={cfg.selection.min_safe_rate!r} is invalid: expected a number in [0, 1].")
    algorithm.check(cfg)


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


def real_step_accounting(cfg: DictConfig, run: TrainingRun) -> dict:
    """Every real env step that shapes the result: the training batches, plus the training-time evaluations when the selection rule reads them.

    ``selection.rule=best`` chooses among the training-time evaluations, so their episodes are data
    and count; with ``imagined`` (the default: it compares evaluations in the model) or ``last`` they
    only monitor the run and do not. The final measurement (the
    reported s_e and J on fresh seeds) and the noise-free simulator runs behind Delta are listed,
    not counted. ``evaluations`` gives s_e and J against the real steps counted up to each one.
    """
    horizon = int(run.real_env.horizon)
    training = int(run.trainer.collected_frames)
    per_evaluation = int(cfg.evaluation.episodes) * horizon
    counted = run.selection.rule == "best"
    evaluations = [
        dict(h, real_env_steps=(h["iteration"] + 1) * run.frames_per_batch + (k + 1) * per_evaluation * counted)
        for k, h in enumerate(run.evaluation.history)
    ]
    evaluation = len(evaluations) * per_evaluation
    return {
        "real_env_steps": training + evaluation * counted,
        "real_env_steps_detail": {
            "training": training, "evaluation": evaluation, "evaluation_counted": counted,
            "final_measurement": int(cfg.final.episodes) * horizon,
        },
        "iterations": int(training // run.frames_per_batch),
        # the training-time evaluations (fresh seeds in the final measurement): s_e against real env steps
        "evaluations": evaluations,
    }


def final_report(cfg: DictConfig, run: TrainingRun, run_dir: Path) -> dict:
    """Measure the selected policy on fresh seeds, write ``metrics.json`` and the plots, return the metrics.

    Every run reports s_e with its interval, J, the training-time evaluations and the system's task
    metrics (:meth:`~sbrl.envs.ControlSystem.task_metrics`); the algorithm adds its own
    (:meth:`~sbrl.trainers.algorithms.TrainingRun.final_measurement`: the soft barrier's bound) and
    draws its pictures.
    """
    started = time.perf_counter()
    if run.selection.rule == "imagined_last_model":  # the imagined evaluations' next seed: states and noise none of them drew
        run.selection.rescore(run.selection.evaluation.seed + run.selection.evaluation.count)
    selected = run.selection.restore()
    barrier = getattr(run, "barrier", None)
    save_atomic({"policy": run.policy.state_dict(), "barrier": None if barrier is None else barrier.state_dict()}, run_dir / POLICY_FILE)
    real = rollout_policy(run.real_env, run.policy, cfg.final.episodes, seed=derived_seed(cfg.seed, SeedStream.FINAL_EVALUATION))
    evaluation = summarize_rollout(real)
    metrics = {
        "system": cfg.env.real.name, "algo": cfg.algo.name, "seed": cfg.seed,
        "selection": {"rule": run.selection.rule, "min_safe_rate": cfg.selection.min_safe_rate, "iteration": selected,
                      "compared": run.selection.history, **({"rescored": run.selection.rescored} if run.selection.rescored else {})},
        "safe_rate": evaluation.safe_rate, "safe_rate_ci": [evaluation.ci_low, evaluation.ci_high],
        "return_mean": evaluation.return_mean, "return_std": evaluation.return_std,
        "evaluation_episodes": evaluation.episodes, "first_unsafe_steps": evaluation.first_unsafe_steps,
        **real_step_accounting(cfg, run),
        "training_safety": dict(run.hooks.training_safety.totals, per_batch=run.hooks.training_safety.history),
    }
    states = torch.cat((real.get("observation")[:, :1], real.get(("next", "observation"))), 1).cpu()
    unsafe = real.get(("next", "cost")).squeeze(-1).amax(-1).cpu() > 0
    metrics.update(run.real_env.system.task_metrics(states))
    # s_e and J are kept before the bounds run; "incomplete" marks the file until the final write
    (run_dir / "metrics.json").write_text(json.dumps(dict(metrics, incomplete="the final measurement did not finish"), indent=2))
    errors = {}
    try:
        metrics.update(run.final_measurement(cfg, evaluation))
    except Exception as err:  # a failing bound must not cost the run its measured s_e and J
        errors["final_measurement"] = f"{type(err).__name__}: {err}"
    if cfg.plots:
        try:
            metrics["plots"] = [Path(p).name for p in run.plots(cfg, run_dir, states, unsafe)]
        except Exception as err:
            errors["plots"] = f"{type(err).__name__}: {err}"
    if errors:
        metrics["errors"] = errors
        for where, text in errors.items():
            print(f"sbrl-train: the {where.replace('_', ' ')} failed ({text}); metrics.json keeps everything else", file=sys.stderr)
    # training (summed over resumed parts), then this measurement (selection, bound, plots)
    final_seconds = time.perf_counter() - started
    metrics["timing"] = {"train_seconds": run.clock_total, "final_seconds": final_seconds,
                         "phases": dict(run.hooks.clock.seconds, final_measurement=final_seconds)}
    metrics["config"] = OmegaConf.to_container(cfg, resolve=True)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def real_steps_text(metrics: dict) -> str:
    detail = metrics["real_env_steps_detail"]
    evaluation = "selection evaluations" if detail["evaluation_counted"] else "monitoring evaluations not counted"
    return (f"{metrics['real_env_steps']:,} (training {detail['training']:,} + {evaluation} {detail['evaluation']:,}) "
            f"over {metrics['iterations']} iterations")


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

        def flag(key: str) -> str:
            text = "valid" if b["valid"].get(key) else "INVALID (above s_e)"
            return text + (f", vacuous: {b['vacuous'][key]}" if b.get("vacuous", {}).get(key) else "")

        ville = f"{100 * b['ville']:.1f}%  {flag('ville')}" if b.get("ville") is not None else b.get("conditions", {}).get("ville", "null")
        rows += [
            ("c-martingale bound", f"{100 * b['c_martingale']:.1f}%  {flag('c_martingale')}  (headline; c={b['c']:.2g}, less {b.get('unseen', 0.0):.2g} unseen)"),
            ("Ville 1 - eta/lam_u", ville),
            ("1 - eta (paper's)", f"{100 * b['practical']:.1f}%  {flag('practical')}  (can exceed the truth: docs/certificates.md)"),
            ("Delta", ", ".join(f"{d:.3f}" for d in b["delta"])),
        ]
    if "data_only_bound" in metrics:
        d = metrics["data_only_bound"]
        valid = "valid" if d["bound"] <= metrics["safe_rate"] else "INVALID (above s_e)"
        rows.append(("data-only bound", f"{100 * d['bound']:.1f}%  {valid}{', vacuous: ' + d['vacuous'] if d['vacuous'] else ''}  "
                     f"(eps={d['model_error']['epsilon']:.2g} from {d['model_error']['transitions']:,} held-out real transitions; no simulator)"))
    if "grid_check" in metrics and "null" in metrics["grid_check"]:
        rows.append(("grid check", "null: " + metrics["grid_check"]["null"]))
    elif "grid_check" in metrics:
        g = metrics["grid_check"]
        verdict = "holds" if g["holds"]["supermartingale"] else "FAILS"
        rows.append(("grid check (all of S)", f"supermartingale {verdict}: certified c={g['c_certified']:.2g} per step (grid max "
                     f"{g['increase_max_grid']:.2g}); eta<={g['eta_certified']:.3g}, lam_u>={g['lam_u_certified']:.3g}; "
                     f"c-martingale bound on all of S {100 * g['c_martingale_certified']:.1f}% (of the model)"))
    if "grid_barrier_bound" in metrics and "null" in metrics["grid_barrier_bound"]:
        rows.append(("grid barrier c-martingale", "null: " + metrics["grid_barrier_bound"]["null"]))
    elif "grid_barrier_bound" in metrics:
        g = metrics["grid_barrier_bound"]
        valid = "valid" if g["valid"].get("c_martingale") else "INVALID (above s_e)"
        made = g["synthesis"]
        rows.append(("grid barrier c-martingale", f"{100 * g['c_martingale']:.1f}%  {valid}{', vacuous: ' + g['vacuous']['c_martingale'] if g['vacuous'].get('c_martingale') else ''}  "
                     f"(eta={g['eta']:.3g}, c={g['c']:.2g}, value iteration on {made['nodes']:,} nodes, "
                     f"{'converged' if made['converged'] else 'not converged'}; needs Delta, as the practical bound)"))
    if "cartpole_balance" in metrics:
        c = metrics["cartpole_balance"]
        rows.append(("pole, last 10 steps", f"mean |theta| {c['last10_abs_theta_mean']:.3f}, balanced (<0.1) in {100 * c['balanced_share']:.0f}%"))
    rows += [
        ("selected iteration", f"{metrics['selection']['iteration']} (rule: {metrics['selection']['rule']})"),
        ("real env steps", real_steps_text(metrics)),
        ("unsafe while training", f"{metrics['training_safety']['unsafe_episodes']:,} of {metrics['training_safety']['episodes']:,} collected real episodes"),
        ("time", f"{metrics['timing']['train_seconds']:.0f} s training + {metrics['timing']['final_seconds']:.0f} s final measurement"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def run_training(cfg: DictConfig, run_dir: Path) -> dict:
    """Check ``cfg``, train (resuming from ``run_dir``'s checkpoint if there is one) and report."""
    check_train_config(cfg)
    if not cfg.progress:  # TorchRL's INFO lines follow the progress switch
        logging.getLogger("torchrl").setLevel(logging.WARNING)
    previous_threads = torch.get_num_threads()
    if cfg.get("threads") is not None:
        torch.set_num_threads(cfg.threads)
    final_threads = OmegaConf.select(cfg, "final.threads") or previous_threads
    try:
        return _train_and_report(cfg, Path(run_dir), final_threads)
    finally:
        torch.set_num_threads(previous_threads)


def _train_and_report(cfg: DictConfig, run_dir: Path, final_threads: int) -> dict:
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
        close_progress_bar(run.trainer)
    run.clock_total = run.checkpoint.extra()["train_seconds"]
    torch.set_num_threads(final_threads)  # the final measurement's batches are large: every core pays off there
    metrics = final_report(cfg, run, run_dir)
    summary = f"{format_summary(metrics)}\nsaved {run_dir / 'metrics.json'} and {run_dir / POLICY_FILE}"
    print(summary)
    with open(run_dir / "train.log", "a") as log:
        log.write(summary + "\n")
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
