"""Roll out every benchmark system under a simple hand-written policy and print its safe rate.

This is the quick check that the install works (``python -m sbrl.demo``); the policies are not
learned: a slow linear stabiliser for ``sde2d``, zero force for ``cartpole``, zero thrust for
``rocket`` and hover thrust for ``quadrotor``.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from sbrl.envs import make
from sbrl.stats import clopper_pearson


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


def run_demo(episodes: int = 500, seed: int = 0) -> list[dict]:
    """Safe rate (with a 95% Clopper–Pearson interval) and mean return of each demo policy."""
    rows = []
    for name, (label, gain, offset) in DEMO_POLICIES.items():
        env = make(name, batch_size=episodes, seed=seed)
        policy = TensorDictModule(ConstantPlusLinear(gain, offset), in_keys=["observation"], out_keys=["action"])
        start = time.perf_counter()
        with torch.no_grad():
            td = env.rollout(env.horizon, policy, break_when_any_done=False)
        seconds = time.perf_counter() - start
        safe = int((td["next", "cost"].amax(dim=(-2, -1)) == 0).sum())
        low, high = clopper_pearson(safe, episodes)
        ret = td["next", "reward"].sum(dim=(-2, -1))
        rows.append(
            dict(system=name, policy=label, safe_rate=safe / episodes, ci=(low, high),
                 ret_mean=float(ret.mean()), ret_std=float(ret.std()), seconds=seconds)
        )
    return rows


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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=500, help="trajectories per system (default 500)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes} must be >= 1")
    print(format_table(run_demo(args.episodes, args.seed), args.episodes))


if __name__ == "__main__":
    main()
