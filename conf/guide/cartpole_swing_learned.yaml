# @package _global_
# The guided phase with the learned model on cartpole (the command behind results/cartpole/soft_barrier):
#   sbrl-train env=cartpole +guide=cartpole_swing_learned seed=0
# A random first batch fits the first model (kinematics prior, beta-NLL); the plan through it is held at
# the model's equilibrium once within `hold_within` of it; the plan's tracker collects the next
# len(label_noise) real batches with its forces perturbed by those shares; a tracked batch with more than
# `replan_above` of its episodes unsafe drops the plan and plans again (at most `replans` times); at the
# last iteration the policy is fitted to the tracker's forces at the real states and at the states of its
# safe imagined runs. No policy phase follows; the last policy is reported. Keys: GuideConfig.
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
