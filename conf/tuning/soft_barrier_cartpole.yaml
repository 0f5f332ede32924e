# @package _global_
# the soft barrier's loop on cartpole (what differs from the defaults)
algo:
  policy:
    lie_states: null              # the supermartingale term at every imagined state
  loop:
    policy_lr: 1.0e-3
