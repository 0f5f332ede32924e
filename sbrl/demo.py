"""Roll out every benchmark system under its reference controller and print its safe rate and return.

This is the quick check that the install works (``python -m sbrl.demo``, a Hydra app configured by
``conf/demo.yaml``); the policies are not learned: the hand-written controllers of
:mod:`sbrl.control` (LQR on ``sde2d`` and ``cartpole``, a position PD on ``rocket``, a cascaded PD
on ``quadrotor``), the bars a learned policy must clear.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import hydra.core.hydra_config

import torch
from omegaconf import DictConfig

from sbrl.control import REFERENCE_CONTROLLERS, reference_controller
from sbrl.envs import make
from sbrl.evaluation import summarize_rollout

CONFIG_DIR = Path(__file__).resolve().parent / "conf"


def run_demo(episodes: int = 500, seed: int = 0, systems=None, device="cpu") -> list[dict]:
    """Safe rate (with a 95% Clopper–Pearson interval) and mean return of each system's reference controller."""
    rows = []
    for name in systems or REFERENCE_CONTROLLERS:
        label = REFERENCE_CONTROLLERS[name][0]
        env = make(name, batch_size=episodes, seed=seed, device=device)
        policy = reference_controller(env)
        start = time.perf_counter()
        with torch.no_grad():
            td = env.rollout(env.horizon, policy, break_when_any_done=False)
        seconds = time.perf_counter() - start
        result = summarize_rollout(td)
        states = torch.cat((td["observation"][:, :1], td["next", "observation"]), dim=1)
        rows.append(
            dict(system=name, policy=label, safe_rate=result.safe_rate, ci=(result.ci_low, result.ci_high),
                 ret_mean=result.return_mean, ret_std=result.return_std, seconds=seconds, **env.system.task_metrics(states),
                 _states=states, _unsafe=td["next", "cost"].amax(dim=(-2, -1)) > 0, _env=env)
        )
    return rows


def save_results(rows: list[dict], out_dir: Path) -> tuple[Path, Path]:
    """Write ``metrics.json`` and ``trajectories.png`` (trajectories over the unsafe set) to ``out_dir``."""
    import json

    import matplotlib.pyplot as plt

    from sbrl.plotting import plot_trajectories, save_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    metrics_path = out_dir / "metrics.json"
    metrics_path.write_text(json.dumps(metrics, indent=2))
    fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3.6), squeeze=False)
    for ax, r in zip(axes[0], rows):
        system = r["_env"].system
        plot_trajectories(
            ax, r["_states"], r["_unsafe"], system.safety_spec.unsafe_set, dims=(0, 1),
            names=system.state_names[:2], title=f"{r['system']}: {r['policy']}\nsafe {100 * r['safe_rate']:.1f}%",
        )
    return metrics_path, save_figure(fig, out_dir / "trajectories.png")


def format_table(rows: list[dict], episodes: int) -> str:
    lines = [
        f"{'system':<10} {'policy':<42} {'safe rate':>9}  {'95% CI':<17} {'return':>16} {'time':>7}",
        "-" * 108,
    ]
    for r in rows:
        ci = f"[{100 * r['ci'][0]:.1f}, {100 * r['ci'][1]:.1f}]%"
        lines.append(
            f"{r['system']:<10} {r['policy']:<42} {100 * r['safe_rate']:>8.1f}%  {ci:<17} "
            f"{r['ret_mean']:>9.1f} ± {r['ret_std']:<5.1f} {r['seconds']:>6.2f}s"
        )
    lines.append(f"({episodes} real trajectories per system, full horizon, noise on)")
    return "\n".join(lines)


def check_config(cfg) -> None:
    """Reject impossible demo settings before anything runs."""
    from sbrl.envs import SYSTEMS

    if not isinstance(cfg.episodes, int) or cfg.episodes < 1:
        raise ValueError(f"episodes={cfg.episodes!r} is invalid: expected an integer >= 1.")
    unknown = [name for name in cfg.systems if name not in SYSTEMS]
    if unknown or len(cfg.systems) == 0:
        raise ValueError(f"systems={list(cfg.systems)!r}: unknown {unknown}; choose from {', '.join(SYSTEMS)}.")
    torch.device(cfg.device)  # raises on a malformed device string


@hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="demo")
def main(cfg: DictConfig) -> None:
    check_config(cfg)
    rows = run_demo(cfg.episodes, cfg.seed, systems=list(cfg.systems), device=cfg.device)
    print(format_table(rows, cfg.episodes))
    out_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    metrics, picture = save_results(rows, out_dir)
    print(f"saved {metrics} and {picture}")


if __name__ == "__main__":
    main()
