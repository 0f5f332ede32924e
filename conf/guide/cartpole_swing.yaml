# @package _global_
# The guided phase (sbrl.trainers.guide_phase.GuideConfig) that finds cartpole's safe swing, and the
# loop it was measured with (README: results, cartpole):
#   sbrl-train env=cartpole algo.model=known +guide=cartpole_swing seed=0
# a plan 0.6 outside Su (x >= -0.15), solved again with the forces within +-14, the velocities kept in
# S's box, tracked with theta's weight 30 and distilled at the first iteration; then 3 iterations of
# the policy phase at a tenth of its rate
algo:
  guide:
    iterations: [0]
    clearance: 0.6
    action_share: 0.7
    bounded_states: [2, 3]
    state_weights: [10.0, 30.0, 1.0, 1.0]
    action_weights: [0.1]
  loop:
    policy_lr: 1.0e-4
env:
  iterations: 4
