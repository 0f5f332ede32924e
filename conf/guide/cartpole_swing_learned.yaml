# @package _global_
# The guided phase with the learned model on cartpole (README: results, cartpole):
#   sbrl-train env=cartpole +guide=cartpole_swing_learned seed=0
# the first batch of uniformly random forces fits the first model (the kinematics prior); the plan
# through it (as in cartpole_swing: 0.6 outside Su, forces within +-14, the velocities in S's box) is
# tracked on the real system for the next eight batches, its forces perturbed by 0, 2.5, 5 and 10% of
# their half-range twice over; a tracked batch with more than 10% of its episodes unsafe drops the
# plan and plans again through the model refitted on it (twice at most); at the last iteration the
# policy (width 256) is fitted to the tracker's forces at the real states and at 2,000 imagined runs
# per share through the refitted model; no policy phase follows (with the learned model it traded the
# swing away), and the last policy is the one reported. Seeds 0, 1, 2: 100.0 / 100.0 / 99.8% safe,
# balanced 82 / 86 / 87%, a valid bound on seed 0, 560-777 s (2026-12-22)
algo:
  init_random_batches: 1
  networks:
    model_kinematics: true
    policy_hidden: 256
  loop:
    model_steps: 1500
    model_lr_decay: 0.999
  guide:
    iterations: [0]
    distil_on: both
    replans: 2
    label_noise: [0.0, 0.025, 0.05, 0.1, 0.0, 0.025, 0.05, 0.1]
    clearance: 0.6
    action_share: 0.7
    bounded_states: [2, 3]
    state_weights: [10.0, 30.0, 1.0, 1.0]
    action_weights: [0.1]
env:
  iterations: 9
selection:
  rule: last
