"""The reference controllers (sbrl.control) on every system: s_e with its 95% interval, J, and the task metrics.

    python benchmarks/reference_controllers.py              # 10,000 real runs per system
    python benchmarks/reference_controllers.py --episodes 2000

These are the bars of the comparison: a learned policy must be safe and do the task at least as
well (one seed, noise on, full horizon).
"""

import argparse
import time

import torch

from sbrl.control import REFERENCE_CONTROLLERS, reference_controller
from sbrl.envs import make
from sbrl.evaluation import rollout_policy, summarize_rollout

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--episodes", type=int, default=10_000)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {args.episodes} runs per system, seed {args.seed}")
print(f"| system | controller | s_e | 95% CI | J | task | seconds |\n|---|---|---|---|---|---|---|")
for name, (label, _) in REFERENCE_CONTROLLERS.items():
    env = make(name)
    start = time.perf_counter()
    td = rollout_policy(env, reference_controller(env), args.episodes, seed=args.seed)
    result = summarize_rollout(td)
    seconds = time.perf_counter() - start
    states = torch.cat((td["observation"][:, :1], td["next", "observation"]), 1)
    task = env.system.task_metrics(states)
    task_text = "; ".join(f"{k}: " + ", ".join(f"{kk} {vv:.3g}" for kk, vv in v.items()) for k, v in task.items()) or "-"
    print(f"| {name} | {label} | {100 * result.safe_rate:.2f}% | [{100 * result.ci_low:.2f}, {100 * result.ci_high:.2f}] "
          f"| {result.return_mean:.1f} ± {result.return_std:.1f} | {task_text} | {seconds:.1f} |")
