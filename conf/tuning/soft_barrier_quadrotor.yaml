# @package _global_
# the soft barrier's loop on quadrotor (what differs from the defaults)
algo:
  networks:
    model_kinematics: true        # r_dot = v and the quaternion's turn as the model's drift prior
  policy:
    lie_states: null              # the supermartingale term at every imagined state
  loop:
    policy_steps: 30
    policy_lr: 1.0e-3
    model_normalization: state_space   # the model's inputs normalised by S's box, not by the first data
