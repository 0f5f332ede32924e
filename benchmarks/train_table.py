"""Full sbrl-train runs, one at a time, into the layout of results/ (results/<system>/<algo>/seed<k>), and their per-seed table.

    python benchmarks/train_table.py                                 # sde2d, seeds 0-4
    python benchmarks/train_table.py --systems cartpole rocket quadrotor --seeds 0
    python benchmarks/train_table.py --algos ppo ppo_lag focops --seeds 0 1 2   # the baselines
    python benchmarks/train_table.py --report-only   # print the table of the runs in results/

Each run is ``python -m sbrl.train env=<system> seed=<k> hydra.run.dir=<out>/<system>/<algo>/seed<k>``
(plus any ``--override``); runs go one after another, because two at once slow each other down on
two cores. A directory that already has a ``metrics.json`` is not rerun.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch


def run(system: str, seed: int, algo: str, out: Path, overrides: list[str], timeout: float | None = None) -> Path | None:
    run_dir = out / system / algo / f"seed{seed}"
    if not (run_dir / "metrics.json").exists() or "incomplete" in json.loads((run_dir / "metrics.json").read_text()):
        cmd = [sys.executable, "-m", "sbrl.train", f"env={system}", f"algo={algo}", f"seed={seed}", f"hydra.run.dir={run_dir}",
               "progress=false", *overrides]
        print("$", " ".join(cmd[1:]), flush=True)
        start = time.perf_counter()
        try:
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=timeout)
        except subprocess.TimeoutExpired:
            print(f"  stopped after {timeout:.0f} s (--timeout); its checkpoint resumes it", flush=True)
            return None
        except subprocess.CalledProcessError as err:
            print(f"  FAILED with exit code {err.returncode} (its error is above); the table goes on without it", flush=True)
            return None
        print(f"  done in {time.perf_counter() - start:.0f} s", flush=True)
    return run_dir / "metrics.json"


def table(paths: list[Path]) -> str:
    header = "| system | algo | seed | s_e | 95% CI | 1 - eta | c-mart. | Delta | J | balanced | train s | + final s | real steps |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for path in paths:
        m = json.loads(path.read_text())
        b = m.get("bound", {})
        fmt_bound = lambda key: f"{100 * b[key]:.1f}%{'' if b['valid'].get(key) else ' (invalid)'}" if b else "-"  # noqa: E731
        balance = m.get("cartpole_balance")
        theta = "-" if balance is None else f"{balance['last10_abs_theta_mean']:.3f} rad"
        final = f"{m['timing']['final_seconds']:.0f}" if "final_seconds" in m["timing"] else "-"
        lines.append(
            f"| {m['system']} | {m['algo']} | {m['seed']} | {100 * m['safe_rate']:.1f}% | "
            f"[{100 * m['safe_rate_ci'][0]:.1f}, {100 * m['safe_rate_ci'][1]:.1f}] | {fmt_bound('practical')} | "
            f"{fmt_bound('c_martingale')} | {', '.join(f'{d:.3f}' for d in b.get('delta', []))} | "
            f"{m['return_mean']:.1f} | {theta} | "
            f"{m['timing']['train_seconds']:.0f} | {final} | {m['real_env_steps']:,} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--systems", nargs="+", default=["sde2d"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--algos", nargs="+", default=["soft_barrier"], help="soft_barrier, ppo, ppo_lag, focops, reference")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--override", action="append", default=[], help="a Hydra override for every run")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--timeout", type=float, default=None, help="seconds before a run is stopped (resumable)")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if args.report_only:
        paths = sorted(args.out.rglob("metrics.json"))
    else:
        paths = [run(system, seed, algo, args.out, args.override, args.timeout)
                 for system in args.systems for algo in args.algos for seed in args.seeds]
        paths = [p for p in paths if p is not None]
    print(table(paths))


if __name__ == "__main__":
    main()
