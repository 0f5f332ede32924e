# @package _global_
# the soft barrier's loop on quadrotor (what differs from sde2d's defaults)
algo:
  loop:
    policy_steps: 30
    policy_lr: 1.0e-3
