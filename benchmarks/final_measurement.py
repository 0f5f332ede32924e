"""The final measurement of a finished run under other bound sizes, side by side: seconds, unseen and the bounds.

    python benchmarks/final_measurement.py RUN_DIR --run seed=0 \
        --sizes "algo.bound.episodes=200 algo.bound.samples=8192" "algo.bound.episodes=2000 algo.bound.samples=131072"

``RUN_DIR`` holds a finished ``sbrl-train`` run (its ``checkpoint.pt``); ``--run`` repeats the
overrides it was trained with (a ``threads=`` among the sizes sets the measurement's threads). For each entry of ``--sizes`` the run directory is copied, its
``metrics.json`` removed, and ``sbrl-train`` rerun there with those overrides: it restores the trained
run from the checkpoint and repeats only the final measurement. No real env step is taken beyond the
final measurement's own. Prints each setting's final-measurement seconds (``timing.final_seconds``),
``unseen`` and bounds, and the seconds' ratio to the first setting, with the thread count.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch


def measure(run_dir: Path, run: list[str], sizes: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / "run"
        shutil.copytree(run_dir, copy)
        (copy / "metrics.json").unlink(missing_ok=True)
        cmd = [sys.executable, "-m", "sbrl.train", *run, *sizes, "progress=false", "plots=false", f"hydra.run.dir={copy}"]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
        return json.loads((copy / "metrics.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--run", nargs="*", default=[], help="the overrides the run was trained with")
    parser.add_argument("--sizes", nargs="+", required=True, help="one quoted list of overrides per setting")
    args = parser.parse_args()
    if not (args.run_dir / "checkpoint.pt").is_file():
        raise SystemExit(f"{args.run_dir} has no checkpoint.pt: give the directory of a finished sbrl-train run.")
    print(f"torch.get_num_threads() here: {torch.get_num_threads()}; each run sets its own (threads=, default 1)")
    print("| sizes | threads | final s | ratio | unseen | c-martingale | data-only | 1 - eta |")
    print("|---|---|---|---|---|---|---|---|")
    first = None
    for sizes in args.sizes:
        m = measure(args.run_dir, args.run, sizes.split())
        seconds = m["timing"]["final_seconds"]
        first = first or seconds
        b, d = m["bound"], m.get("data_only_bound", {})
        threads = m["config"].get("threads")
        print(f"| {sizes} | {threads} | {seconds:.1f} | {seconds / first:.2f} | {b['unseen']:.2g} | {100 * b['c_martingale']:.3f}% | "
              f"{100 * d.get('bound', float('nan')):.3f}% | {100 * b['practical']:.3f}% |", flush=True)


if __name__ == "__main__":
    main()
