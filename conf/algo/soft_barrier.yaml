# The soft-barrier method (Wang et al., ICML 2023). Schema and defaults: sbrl.configs.SoftBarrierAlgoConfig
# (the losses' own signatures for barrier and policy, PhaseSizes for loop); this file holds only what
# differs from them. Keys: docs/configuration.md.
defaults:
  - /sbrl/schema/soft_barrier@_here_
  - _self_

barrier:                    # sbrl.objectives.BarrierLoss
  lie_weight_max: 100.0     # the cap of the adaptive supermartingale weight

policy:                     # sbrl.objectives.SoftBarrierPolicyLoss
  eta_weight: 0.3           # weight of the barrier term against the normalised return
  eta_penalty: log          # penalise -log(1 - B): a gradient where B saturates at 1
  lie_states: 1024          # imagined states (drawn afresh each step) at which the supermartingale term is evaluated

expectation:                # sbrl.modules.GaussianExpectation: E[B(s') | s] of the model's step
  max_points: 16            # the most quadrature nodes per state
