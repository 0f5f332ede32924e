"""The generality suite: sbrl-train's defaults on systems outside the paper's four, against each one's hand-written controller.

    python benchmarks/generality.py                          # every system, seed 0
    python benchmarks/generality.py --systems wall_cart --seeds 0 1 2 --out outputs/generality

Each system of ``benchmarks/generality_systems.py`` is trained by ``sbrl-train`` exactly as a user's
own system would be (``env.real.system=<its class>``), with the defaults and nothing else but the
task's budget (``env.iterations``, ``env.real.batch_size``); its hand-written controller is
measured on the same 500-run protocol. Prints per system and seed: s_e, J, the headline bound, the
unsafe training episodes, the controller's s_e and J, and the wall time, with the thread count.
A system's result counts when it is at least 99.9% safe and its J is at least the controller's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
BUDGET = {"navigation": (8, 64), "torque_pendulum": (6, 64), "wall_cart": (6, 64)}  # (iterations, real batch size)


def train(name: str, seed: int, out: Path, overrides: list[str]) -> tuple[dict, float]:
    from generality_systems import REFERENCES

    cls = REFERENCES[name][0]
    run_dir = out / name / f"seed{seed}"
    iterations, batch = BUDGET[name]
    cmd = [sys.executable, "-m", "sbrl.train", f"env.real.name={name}", f"env.real.system=generality_systems.{cls.__name__}",
           f"env.iterations={iterations}", f"env.real.batch_size={batch}", f"seed={seed}", f"hydra.run.dir={run_dir}",
           "progress=false", *overrides]
    started = time.perf_counter()
    if not (run_dir / "metrics.json").exists() or "incomplete" in json.loads((run_dir / "metrics.json").read_text()):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH")) if p))
        done = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd[1:])} failed:\n{done.stderr[-3000:]}")
    return json.loads((run_dir / "metrics.json").read_text()), time.perf_counter() - started


def reference(name: str, episodes: int = 500, seed: int = 0):
    from generality_systems import REFERENCES
    from sbrl.envs import SafeControlEnv
    from sbrl.evaluation import evaluate_policy

    cls, controller = REFERENCES[name]
    system = cls()
    return evaluate_policy(SafeControlEnv(system, batch_size=8, seed=seed), controller(system), episodes=episodes, seed=seed)


def main() -> None:
    sys.path.insert(0, str(HERE))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=list(BUDGET))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/generality"))
    parser.add_argument("--override", action="append", default=[], help="a Hydra override for every run")
    args = parser.parse_args()
    print(f"torch.get_num_threads(): {torch.get_num_threads()} here; each run trains on threads=1 (sbrl-train's default)")
    print("| system | seed | s_e | J | bound (c-martingale) | unsafe training episodes | controller s_e | controller J | counts | time s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.systems:
        ref = reference(name)
        for seed in args.seeds:
            m, seconds = train(name, seed, args.out, args.override)
            counts = m["safe_rate"] >= 0.999 and m["return_mean"] >= ref.return_mean
            print(f"| {name} | {seed} | {100 * m['safe_rate']:.1f}% | {m['return_mean']:.1f} | {100 * m.get('headline_bound', 0.0):.2f}% | "
                  f"{m['training_safety']['unsafe_episodes']} of {m['training_safety']['episodes']} | {100 * ref.safe_rate:.1f}% | "
                  f"{ref.return_mean:.1f} | {'yes' if counts else 'no'} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
