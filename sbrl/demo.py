"""Roll out every benchmark system under a simple hand-written policy and print its safe rate.

This is the quick check that the install works (``python -m sbrl.demo``, a Hydra app configured by
``conf/demo.yaml``); the policies are not
learned: a slow linear stabiliser for ``sde2d``, zero force for ``cartpole``, zero thrust for
``rocket`` and hover thrust for ``quadrotor``.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import hydra.core.hydra_config

import torch
from tensordict.nn import TensorDictModule
from omegaconf import DictConfig
from torch import nn

from sbrl.envs import make
from sbrl.stats import clopper_pearson

CONFIG_DIR = Path(__file__).resolve().parent / "conf"


class ConstantPlusLinear(nn.Module):
    """``a = offset + gain @ s``: a fixed, hand-written policy."""

    def __init__(self, gain, offset):
        super().__init__()
        self.register_buffer("gain", torch.as_tensor(gain, dtype=torch.float32))
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32))

    def forward(self, state):
        return self.offset + state @ self.gain.T


DEMO_POLICIES = {
    "sde2d": ("linear u = -0.5 s1 - 3.3 s2", [[-0.5, -3.3]], [0.0]),
    "cartpole": ("zero force", [[0.0] * 4], [0.0]),
    "rocket": ("zero thrust", [[0.0] * 13] * 3, [0.0] * 3),
    "quadrotor": ("hover thrust 2.5", [[0.0] * 13] * 4, [2.5] * 4),
}


def run_demo(episodes: int = 500, seed: int = 0, systems=None, device="cpu") -> list[dict]:
    """Safe rate (with a 95% Clopper–Pearson interval) and mean return of each demo policy."""
    rows = []
    for name in systems or DEMO_POLICIES:
        label, gain, offset = DEMO_POLICIES[name]
        env = make(name, batch_size=episodes, seed=seed, device=device)
        policy = TensorDictModule(ConstantPlusLinear(gain, offset).to(env.device), in_keys=["observation"], out_keys=["action"])
        start = time.perf_counter()
        with torch.no_grad():
            td = env.rollout(env.horizon, policy, break_when_any_done=False)
        seconds = time.perf_counter() - start
        safe = int((td["next", "cost"].amax(dim=(-2, -1)) == 0).sum())
        low, high = clopper_pearson(safe, episodes)
        ret = td["next", "reward"].sum(dim=(-2, -1))
        states = torch.cat((td["observation"][:, :1], td["next", "observation"]), dim=1)
        rows.append(
            dict(system=name, policy=label, safe_rate=safe / episodes, ci=(low, high),
                 ret_mean=float(ret.mean()), ret_std=float(ret.std()), seconds=seconds,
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
        f"{'system':<10} {'policy':<30} {'safe rate':>9}  {'95% CI':<17} {'return':>16} {'time':>7}",
        "-" * 96,
    ]
    for r in rows:
        ci = f"[{100 * r['ci'][0]:.1f}, {100 * r['ci'][1]:.1f}]%"
        lines.append(
            f"{r['system']:<10} {r['policy']:<30} {100 * r['safe_rate']:>8.1f}%  {ci:<17} "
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
