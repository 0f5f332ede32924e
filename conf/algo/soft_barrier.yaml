# The soft-barrier method (Wang et al., ICML 2023), sections 1 to 3 of the method spec.
name: soft_barrier
exploration_std: 0.1        # collector's Gaussian action noise, as a fraction of the action half-range

barrier:                    # sbrl.objectives.BarrierLoss (+ the barrier's pinning)
  pin_unsafe: false         # true: B = 1 on Su by construction (lam_u = 1), see SoftBarrier
  initial_weight: 1.0
  unsafe_weight: 1.0
  lie_weight: 1.0
  lie_margin: 0.0
  lie_tolerance: 1.0e-4
  adaptive_lie_weight: true
  lie_weight_growth: 1.02
  lie_weight_max: 100.0     # the adaptive lie weight stops here (at 1e4, B fell to ~0 on the part of Su near the runs)
  num_initial: 256
  num_unsafe: 256
  unsafe_loss: log

policy:                     # sbrl.objectives.SoftBarrierPolicyLoss
  eta_weight: 0.3           # sde2d, 6 iterations: 1.0 gave J -85.9 / -94.9 (seeds 0 / 2), 0.3 gave -75.6 / -89.1, bounds 1.0
  lie_weight: 1.0
  lie_margin: 0.0
  gamma: 1.0
  temperature: 50.0
  eta_penalty: log          # log: -log(1 - B), keeps a gradient where B saturates; square: eta_traj^2

expectation:                # sbrl.modules.GaussianExpectation: E[B(s') | s] of the model's step
  rule: quadrature
  max_points: 16            # Gauss-Hermite points per state: 16 nodes in 1-D, 4 x 4 in 2-D, sigma points beyond
