# @package _global_
# the soft barrier's loop on cartpole (what differs from sde2d's defaults)
algo:
  loop:
    policy_lr: 1.0e-3
