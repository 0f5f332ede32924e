"""How accurate the world model is where a competent policy goes: Delta under each system's reference controller.

    python benchmarks/model_quality.py                    # every system, both data pipelines
    python benchmarks/model_quality.py --systems cartpole --steps 2000
    python benchmarks/model_quality.py --pipelines data_near_s --members 1 5   # one SDE against an ensemble of 5
    python benchmarks/model_quality.py --systems rocket quadrotor --pipelines data_near_s --kinematics 0 1
    python benchmarks/model_quality.py --systems rocket --pipelines data_near_s --kinematics 1 --hidden 128 256 512
    python benchmarks/model_quality.py --systems rocket quadrotor --pipelines data_near_s --kinematics 1 --body-frame 0 1

Per system: the real data the soft barrier uses today (sde2d 38,400 transitions, cartpole 64,000,
rocket 20,480, quadrotor 40,960), collected by the reference controller (sbrl.control) plus the
collector's Gaussian exploration noise (0.1 of the action half-range); a default NeuralSDE fitted
for --steps Adam steps (batch 512, lr 1e-3 decaying by 0.999 a step), once per pipeline:

* ``data``: the old pipeline, inputs normalised by the data, every transition used, clamp at 6 std;
* ``state_space``: inputs normalised by S's box and the action bounds, transitions leaving S
  dropped, clamp at S's edge;
* ``data_in_s``: inputs normalised by the data inside S's box, transitions leaving the box dropped,
  the raw state clamped to the box and the normalised one at 6 std;
* ``data_near_s``: the same with S's box enlarged by one half-width on every side (twice its size
  about its centre; the default of sbrl-train).

With ``--members`` above 1 the model is a NeuralSDEEnsemble of that size (bootstrapped members,
their Gaussians combined as one for the NLL, a member per trajectory in the Delta rollouts).
With ``--kinematics 1`` the drift takes the system's kinematics as its prior (``NeuralSDE``'s
``drift_prior``, ``algo.networks.model_kinematics``); ``--kinematics 0 1`` fits both side by side.
``--hidden`` sets the drift MLP's width (``algo.networks.model_hidden``; default 128).
With ``--body-frame 1`` the drift is written in the system's body frame (``NeuralSDE``'s ``frame``,
``algo.networks.model_body_frame``; rocket and quadrotor only); ``--body-frame 0 1`` fits both.

It prints the one-step NLL gap to the true transition density on held-out data of the same
controller (per noisy coordinate, nats), Delta (noise-free paired rollouts of the controller over
the full horizon, 100 starts from S0) on the coordinates that define Su with its norm, and the fit
time, with torch.get_num_threads(). Targets (the world-model issue): cartpole Delta_x <= 0.1, rocket
||Delta_r|| <= 1.0, quadrotor ||Delta_position|| <= 0.5.
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.control import reference_controller
from sbrl.envs import Box, SDEModelEnv, make
from sbrl.evaluation import model_mismatch
from sbrl.modules import NeuralSDE, NeuralSDEEnsemble
from sbrl.objectives import SDEModelLoss
from sbrl.stats import gaussian_nll
from sbrl.trainers.algorithms.common import exploration_policy
from sbrl.trainers.model_phase import collect_transitions, fit_model, model_region

BUDGET = {"sde2d": 38_400, "cartpole": 64_000, "rocket": 20_480, "quadrotor": 40_960}


def fit(name: str, train, pipeline: str, steps: int, members: int = 1, kinematics: bool = False, hidden: int = 128, body_frame: bool = False):
    env = make(name)
    system, spec = env.system, env.safety_spec
    torch.manual_seed(0)
    box = pipeline == "state_space"
    inside = pipeline in ("state_space", "data_in_s", "data_near_s")
    region = model_region(spec, 1.0 if pipeline == "data_near_s" else 0.0)
    kind = dict(members=members, hidden=hidden) if members > 1 else dict(hidden=hidden)
    if kinematics:
        kind["drift_prior"] = system.kinematics
    if body_frame:
        kind["frame"] = system.model_frame()
    sde = (NeuralSDEEnsemble if members > 1 else NeuralSDE)(system.state_dim, system.action_dim, input_clip=1.0 if box else 6.0, **kind)
    buffer = ReplayBuffer(storage=LazyTensorStorage(train.shape[0]))
    buffer.extend(train)
    optimizer = torch.optim.Adam(sde.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.999)
    start = time.perf_counter()
    fit_model(
        SDEModelLoss(sde, system.dt), buffer, steps, 512, optimizer=optimizer, scheduler=schedule,
        state_space=Box(*region) if inside else None, state_box=spec.state_box() if box else None,
        action_box=(system.action_low, system.action_high) if box else None, clamp_box=region if inside else None,
    )
    return sde, time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--systems", nargs="+", default=list(BUDGET))
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--pipelines", nargs="+", default=["data", "state_space", "data_in_s", "data_near_s"])
    parser.add_argument("--members", nargs="+", type=int, default=[1], help="ensemble sizes to fit (1: one NeuralSDE)")
    parser.add_argument("--kinematics", nargs="+", type=int, choices=(0, 1), default=[0], help="1: the system's kinematics as the drift's prior")
    parser.add_argument("--hidden", nargs="+", type=int, default=[128], help="widths of the drift MLP to fit")
    parser.add_argument("--body-frame", nargs="+", type=int, choices=(0, 1), default=[0], help="1: the drift in the system's body frame (rocket, quadrotor)")
    args = parser.parse_args(argv)
    flat = [name for name in args.systems if 1 in args.body_frame and make(name).system.model_frame() is None]
    if flat:
        parser.error(f"--body-frame 1 needs a system with a body frame (rocket, quadrotor); {flat} have none.")
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}, {args.steps} steps per fit")
    print("| system | pipeline | members | kinematics | hidden | body frame | transitions | NLL gap per noisy coordinate (nats) | Delta on Su's coordinates | norm | fit s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.systems:
        probe = make(name)
        system = probe.system
        controller = reference_controller(probe)
        data = []
        for seed in (0, 1):  # training data, then held-out data of the same controller
            env = make(name, batch_size=BUDGET[name] // system.horizon, seed=seed)
            torch.manual_seed(seed)
            data.append(collect_transitions(env, BUDGET[name], exploration_policy(controller, env.action_spec, 0.1)))
        train, test = data
        dims = sorted(system.safety_spec.unsafe_set.dims)
        inside = system.safety_spec.state_space.contains(test["observation"]) & system.safety_spec.state_space.contains(test["next", "observation"])
        s, a, s2 = test["observation"][inside], system.clip_action(test["action"][inside]), test["next", "observation"][inside]
        for pipeline in args.pipelines:
            grid = ((m, k, h, b) for m in args.members for k in args.kinematics for h in args.hidden for b in args.body_frame)
            for members, kinematics, hidden, body in grid:
                sde, seconds = fit(name, train, pipeline, args.steps, members, bool(kinematics), hidden, bool(body))
                model = SDEModelEnv.from_env(make(name), sde, batch_size=None, seed=0)
                with torch.no_grad():
                    gap = system.nll_gap(gaussian_nll(s2, *model.transition(s, a)), s, a, s2).mean(0)
                delta = model_mismatch(make(name), model, controller, episodes=100, seed=2)[dims]
                print(f"| {name} | {pipeline} | {members} | {kinematics} | {hidden} | {body} | {train.shape[0]:,} | {[round(x, 3) for x in gap.tolist()]} | "
                      f"{[round(x, 3) for x in delta.tolist()]} | {float(delta.norm()):.3f} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
