"""The evaluator on a known policy: the demo's linear sde2d policy u = -0.5 s1 - 3.3 s2.

Prints s_e with its 95% Clopper–Pearson interval and J over 500 real runs, then the practical
lower bound (Delta from noise-free pairs, a barrier retrained on Su enlarged by Delta) from a
NeuralSDE fitted on 12,800 transitions (half under the policy, half random):

    python benchmarks/evaluate_known_policy.py
"""

import time, torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer
from sbrl.control import LinearFeedback
from sbrl.envs import SDEModelEnv, make
from sbrl.evaluation import evaluate_policy, practical_lower_bound
from sbrl.trainers.model_phase import collect_transitions, fit_model
from sbrl.modules import NeuralSDE, SoftBarrier
from sbrl.objectives import SDEModelLoss

t0 = time.time()
torch.manual_seed(0)
real = make("sde2d", batch_size=64, seed=0)
policy = TensorDictModule(LinearFeedback([[0.5, 3.3]], [0.0, 0.0], [0.0], [-5.0], [5.0]), in_keys=["observation"], out_keys=["action"])
result = evaluate_policy(real, policy, episodes=500, seed=0)
print(f"s_e = {result.safe_rate:.3f}, 95% CI [{result.ci_low:.3f}, {result.ci_high:.3f}], "
      f"J = {result.return_mean:.1f} ± {result.return_std:.1f}")

sde = NeuralSDE(state_dim=2, action_dim=1)
buffer = ReplayBuffer(storage=LazyTensorStorage(100_000))
buffer.extend(collect_transitions(real, frames=6400, policy=policy))
buffer.extend(collect_transitions(real, frames=6400))          # plus random actions
fit_model(SDEModelLoss(sde, dt=real.system.dt), buffer, steps=2000)
model = SDEModelEnv.from_env(real, sde, batch_size=None, seed=0)
bound = practical_lower_bound(real, model, policy, SoftBarrier.from_spec(real.safety_spec),
                              steps=1500, safe_rate=result.safe_rate)
print(f"Delta = {[round(d, 3) for d in bound.delta]}, lam_u = {bound.lam_u:.3f}, "
      f"1 - eta = {bound.practical:.3f}, c-martingale = {bound.c_martingale:.3f}, valid = {bound.valid}")
print(f"{time.time() - t0:.0f} s, torch threads {torch.get_num_threads()}")
