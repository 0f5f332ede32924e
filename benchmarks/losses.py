"""ms per BarrierLoss and SoftBarrierPolicyLoss step (forward + backward) next to plain torch.

The plain implementation computes the same quantities with the same networks, the same quadrature
points and the same noise, without TensorDicts, LossModules or the checks; the ratio is the price
of the library's composability. Run on a quiet machine:

    python benchmarks/losses.py
"""

from __future__ import annotations

import math
import statistics
import time

import torch
from tensordict import TensorDict

from sbrl.envs import SDEModelEnv, make
from sbrl.modules import DeterministicPolicy, NeuralSDE, SoftBarrier
from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss, smooth_max

VISITED, START, REPEATS = 1024, 256, 15


def timed(fn, repeats=REPEATS) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def setup(name):
    torch.manual_seed(0)
    real = make(name, seed=0)
    sde = NeuralSDE(real.system.state_dim, real.system.action_dim)
    model = SDEModelEnv.from_env(real, sde, batch_size=None, seed=0)
    policy = DeterministicPolicy.from_env(real)
    barrier = SoftBarrier.from_spec(real.safety_spec)
    return real, sde, model, policy, barrier


def plain_increase(barrier_net, policy_net, sde, model, states, points, weights, dims, grad_through_step):
    with torch.set_grad_enabled(grad_through_step):
        action = policy_net(states).clamp(model.action_low, model.action_high)
        mean = states + sde.drift(states, action) * model.dt
        std = sde.diffusion(states) * math.sqrt(model.dt)
    offsets = torch.zeros(points.shape[0], states.shape[-1])
    offsets[:, dims] = points
    values = barrier_net(mean + std * offsets.unsqueeze(1))
    expected = (weights.reshape(-1, 1, 1) * values).sum(0)
    outside = ~model.safety_spec.is_unsafe(states)
    return expected - barrier_net(states), outside


def bench(name):
    real, sde, model, policy, barrier = setup(name)
    spec = real.safety_spec
    visited = spec.sample_state_space(VISITED)
    starts = spec.sample_initial(START)
    barrier_loss = BarrierLoss(barrier, model, policy, seed=0, adaptive_lie_weight=False)
    policy_loss = SoftBarrierPolicyLoss(policy, barrier, model)
    td_visited = TensorDict({"observation": visited}, [VISITED])
    td_start = TensorDict({"observation": starts}, [START])

    # the rule the loss picks at these states, taken once for the plain implementation
    with torch.no_grad():
        _, std = model.transition(visited, policy.module(visited))
    dims = barrier_loss.expectation.noisy_dims(std)
    points, weights = (x.float() for x in barrier_loss.expectation.standard_rule(len(dims)))
    g = torch.Generator().manual_seed(0)
    barrier_net, policy_net = barrier.module, policy.module

    def lib_barrier():
        barrier.zero_grad()
        out = barrier_loss(td_visited)
        (out["loss_initial"] + out["loss_unsafe"] + out["loss_lie"]).backward()

    def plain_barrier():
        barrier.zero_grad()
        s0, su = spec.sample_initial(256, g), spec.sample_unsafe(256, g)  # fresh S0 / Su samples, as the loss draws
        inc, outside = plain_increase(barrier_net, policy_net, sde, model, visited, points, weights, dims, False)
        loss = barrier_net(s0).mean() - torch.log(barrier_net(su)).mean() + torch.relu(inc).squeeze(-1)[outside].mean()
        loss.backward()

    horizon, dt = model.horizon, model.dt
    z = torch.randn(horizon, 1, START, spec.state_dim, generator=torch.Generator().manual_seed(1))
    policy_loss.return_scale.fill_(100.0)

    def lib_policy():
        policy.zero_grad()
        out = policy_loss(td_start)
        (out["loss_return"] + out["loss_eta"] + out["loss_lie"]).backward()

    def plain_policy():
        policy.zero_grad()
        s, states, rewards = starts, [starts], []
        for t in range(horizon):
            a = policy_net(s).clamp(model.action_low, model.action_high)
            rewards.append(spec.reward(s, a))
            s = s + sde.drift(s, a) * dt + sde.diffusion(s) * (z[t, 0] * dt**0.5)
            states.append(s)
        traj = torch.stack(states, 1)
        b = barrier_net(traj)
        inc, outside = plain_increase(
            barrier_net, policy_net, sde, model, traj[:, :-1].detach().reshape(-1, spec.state_dim), points, weights, dims, True
        )
        ret = torch.stack(rewards, 1).sum(1).mean()
        loss = -ret / 100.0 + smooth_max(b, 50.0) ** 2 + torch.relu(inc).squeeze(-1)[outside].mean()
        loss.backward()

    for p in list(sde.parameters()) + list(barrier.parameters()):
        p.requires_grad_(False)  # the plain version's freeze, done once
    results = {"policy": (timed(lib_policy), timed(plain_policy))}
    for p in barrier.parameters():
        p.requires_grad_(True)
    results["barrier"] = (timed(lib_barrier), timed(plain_barrier))
    return results, len(dims), points.shape[0]


def main():
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}")
    print(f"BarrierLoss: {VISITED} visited states + 256 S0 + 256 Su; SoftBarrierPolicyLoss: {START} start states, "
          "the env's horizon; default networks; median of 15 forward+backward steps")
    print(f"{'system':<8} {'loss':<22} {'noisy':>5} {'points':>6} {'sbrl ms':>9} {'plain ms':>9} {'ratio':>7}")
    for name in ("sde2d", "rocket"):
        results, k, p = bench(name)
        for label, key in (("BarrierLoss", "barrier"), ("SoftBarrierPolicyLoss", "policy")):
            lib, plain = results[key]
            print(f"{name:<8} {label:<22} {k:>5} {p:>6} {lib:>9.2f} {plain:>9.2f} {lib / plain:>6.2f}x")


if __name__ == "__main__":
    main()
