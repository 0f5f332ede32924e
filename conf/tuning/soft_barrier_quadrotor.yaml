# @package _global_
# the soft barrier's loop on quadrotor (what differs from sde2d's defaults)
algo:
  policy:
    lie_states: null              # every imagined state, as in the committed runs (the subsample is measured on sde2d only)
  loop:
    policy_steps: 30
    policy_lr: 1.0e-3
