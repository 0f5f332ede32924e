# @package _global_
# the soft barrier's loop on rocket (what differs from the defaults)
algo:
  init_random_batches: 3          # real batches of uniformly random actions before the policy's (TorchRL's init_random_frames)
  networks:
    policy_features: body_frame   # position, velocity and gravity also in the body frame (sbrl.control.BodyFrameFeatures)
    model_kinematics: true        # r_dot = v and the quaternion's turn as the model's drift prior
    model_hidden: 256             # the width of the model's drift MLP
  barrier:
    initial_loss: log             # -log(1 - B) on S0: keeps the barrier out of saturation at B = 1
  policy:
    eta_penalty: square           # the squared smooth maximum of B over the imagined states
    state_space_weight: 10.0      # keep the imagined runs inside S, where the barrier and its bounds are defined
    lie_states: null              # the supermartingale term at every imagined state
  bound:
    loss:
      visited_weight: 0.1         # -log(1 - B) on the visited states outside Su, in the bound's retraining
  loop:
    policy_steps: 100
    policy_lr: 3.0e-3
    model_normalization: state_space   # the model's inputs normalised by S's box, not by the first data
    model_steps: 400
selection:
  rule: imagined_last_model       # every iteration's policy scored again under the last model
