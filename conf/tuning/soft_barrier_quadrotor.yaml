# @package _global_
# the soft barrier's loop on quadrotor (what differs from sde2d's defaults)
algo:
  networks:
    model_kinematics: true        # r_dot = v and the quaternion's turn as the model's drift prior (README: the world model in the loop)
  policy:
    lie_states: null              # every imagined state, as in the committed runs (the subsample is measured on sde2d only)
  loop:
    policy_steps: 30
    policy_lr: 1.0e-3
    # the model's inputs normalised by S's box: the first data's spread (the quaternion's z component 0.008
    # on seed 2) no longer fixes a clamp box the later policies leave; with the prior, r_dot = v no longer
    # passes through the clamp. J -935.8 / -935.9 / -938.3 on seeds 0-2 (data: -936.7 / -939.6 / -1168.2)
    model_normalization: state_space
