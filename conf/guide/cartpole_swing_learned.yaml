# @package _global_
# The guided phase with the learned model on cartpole (README: results, cartpole):
#   sbrl-train env=cartpole +guide=cartpole_swing_learned seed=0
# the first batch of uniformly random forces fits the first model (the kinematics prior; the
# beta-NLL, beta 0.5, so that the model fits its mean where the swing is fast instead of widening
# its diffusion); the plan through it (as in cartpole_swing: 0.6 outside Su, forces within +-14,
# the velocities in S's box) is held at the model's equilibrium from its first step within 0.1 of
# S's half-widths of it (the first models' plans reach the upright, swing out and come back), and
# its tracker collects the next eight real batches, its forces perturbed by 0, 2.5, 5 and 10% of
# their half-range twice over; a tracked batch with more than 10% of its episodes unsafe drops the
# plan and plans again through the model refitted on it (twice at most); at the last iteration the
# tracker is solved again along the plan through the refitted model, and the policy (width 256) is
# fitted to its forces at the real states (relabelled) and at the states of its safe imagined runs
# (2,000 per share); no policy phase follows (with the learned model it traded the swing away), and
# the last policy is the one reported. The loop's barrier, pinned to 1 on Su, rests with the policy
# until the fit and then trains on the fitted policy, for the data-only bound. Seeds 0, 1, 2: 100.0%
# safe, balanced in 100% of runs, J -57.5 / -139.6 / -138.3, practical bounds 100.0% (Ville and
# c-martingale 98.5%), data-only bounds 98.4% (no simulator), all valid, 716 / 697 / 833 s (two runs
# side by side, 1 thread each; 2026-12-22)
algo:
  init_random_batches: 1
  networks:
    model_kinematics: true
    policy_hidden: 256
    barrier_pin_unsafe: true
  loop:
    model_steps: 1500
    model_lr_decay: 0.999
    model_nll_beta: 0.5
  guide:
    iterations: [0]
    distil_on: both
    replans: 2
    hold_within: 0.1
    hold_start: first
    fit_gains: refitted
    relabel_real: true
    imagined_runs: safe
    barrier_rests: true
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
