# The soft-barrier method (Wang et al., ICML 2023), sections 1 to 3 of the method spec.
# Schema and defaults: sbrl.configs.SoftBarrierAlgoConfig (the losses' own signatures for barrier and
# policy, PhaseSizes for loop); this file holds only what differs from them, and
# conf/tuning/soft_barrier_<system>.yaml what differs on one system. Measurements behind the values:
# results/train/ and the README's results section.
defaults:
  - /sbrl/schema/soft_barrier@_here_
  - _self_

barrier:                    # sbrl.objectives.BarrierLoss
  lie_weight_max: 100.0     # the adaptive lie weight stops here: at 1e4 B fell to ~0 on the part of Su near the runs

policy:                     # sbrl.objectives.SoftBarrierPolicyLoss
  eta_weight: 0.3           # a larger weight left J lower on sde2d at the same bound
  eta_penalty: log          # -log(1 - B) keeps a gradient where B saturates (square: eta_traj^2)
  lie_states: 1024          # the supermartingale term at 1024 of the 6400 imagined states: a policy step 0.50 -> 0.24 s on sde2d (1 thread)

expectation:                # sbrl.modules.GaussianExpectation: E[B(s') | s] of the model's step
  max_points: 16            # 16 nodes in 1-D, 4 x 4 in 2-D: bounds the cost when the model's diffusion turns 2-D
