"""How close the fitted neural SDE gets to the true transition density of each benchmark system.

``python benchmarks/model_fit.py`` repeats the protocol of ``tests/test_sde_model.py``: about 4000
random-policy transitions from S0 per system (TorchRL collector), a default ``NeuralSDE`` fitted
for 4000 Adam steps (batch 512, lr 3e-3 with cosine decay), then on 4000 held-out transitions it
prints the one-step NLL of the model minus that of the true density per noisy coordinate, and the
fitted diffusion next to the spec's noise, all measured in this run.
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from sbrl.envs import make
from sbrl.trainers.model_phase import collect_transitions, fit_model
from sbrl.modules import NeuralSDE
from sbrl.objectives import SDEModelLoss
from sbrl.stats import gaussian_nll

# (system, episodes, episode length): cartpole and rocket tumble under long random episodes, so
# their data are many short episodes from S0.
PROTOCOL = [("sde2d", 40, 100), ("cartpole", 400, 10), ("rocket", 400, 10), ("quadrotor", 50, 80)]


def main(argv=None):
    parser = argparse.ArgumentParser(description="model fit quality")
    parser.add_argument("--steps", type=int, default=4000)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}, {args.steps} steps")
    for name, episodes, length in PROTOCOL:
        datasets = []
        for seed in (0, 1):
            env = make(name, batch_size=episodes, seed=seed, horizon=length)
            torch.manual_seed(seed)
            datasets.append(collect_transitions(env, episodes * length))
        train, test = datasets
        system = env.system
        torch.manual_seed(0)
        sde = NeuralSDE(system.state_dim, system.action_dim)
        optimizer = torch.optim.Adam(sde.parameters(), lr=3e-3)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, args.steps, eta_min=3e-5)
        rb = ReplayBuffer(storage=LazyTensorStorage(train.shape[0]))
        rb.extend(train)
        start = time.perf_counter()
        fit_model(SDEModelLoss(sde, system.dt), rb, steps=args.steps, batch_size=512, optimizer=optimizer, scheduler=schedule)
        seconds = time.perf_counter() - start
        s, a, s2 = test["observation"], system.clip_action(test["action"]), test["next", "observation"]
        noisy = list(system.noisy_dims)
        with torch.no_grad():
            gap = system.nll_gap(gaussian_nll(s2, *sde.transition(s, a, system.dt)), s, a, s2).mean(0)
            g = sde.diffusion(s).mean(0)
        # noise-free coordinates that move at all (a coordinate that never moves sits at the floor)
        quiet = [i for i in range(system.state_dim) if i not in noisy and g[i] > 2 * sde.diffusion_floor]
        print(f"{name}: {train.shape[0]} transitions, fit {seconds:.1f}s")
        print("  NLL gap (model - true) per noisy coordinate, nats:", [round(x, 3) for x in gap.tolist()])
        print("  fitted g on noisy coordinates:", [round(x, 4) for x in g[noisy].tolist()],
              " spec sigma:", [round(x, 4) for x in system.noise_std[noisy].tolist()])
        ratio = float((g[quiet] / sde.diffusion_scale[quiet]).max()) if quiet else 0.0
        print(f"  noise-free coordinates above the floor: {len(quiet)}; their fitted g over their increment "
              f"spread per sqrt(s), max: {ratio:.4f}")


if __name__ == "__main__":
    main()
