# @package _global_
# the soft barrier's loop on quadrotor (what differs from sde2d's defaults)
algo:
  networks:
    model_kinematics: true        # r_dot = v and the quaternion's turn as the model's drift prior: J -936.7 / -939.6 / -1168.2 on seeds 0-2, against -1035.1 / -1000.2 / -1491.9 without (README)
  policy:
    lie_states: null              # every imagined state, as in the committed runs (the subsample is measured on sde2d only)
  loop:
    policy_steps: 30
    policy_lr: 1.0e-3
