# @package _global_
# The guided phase (sbrl.trainers.guide_phase.GuideConfig) with the known model on cartpole:
#   sbrl-train env=cartpole algo.model=known +guide=cartpole_swing seed=0
# a plan `clearance` outside Su, solved again with the forces within `action_share` of their range and
# the velocities kept in S's box, tracked by time-varying LQR and distilled at the first iteration; then
# the policy phase at a tenth of its rate.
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
