# @package _global_
# the soft barrier's loop on rocket (what differs from sde2d's defaults)
algo:
  # three random first batches (TorchRL's init_random_frames; 22 of the 24 iterations are the policy's): the
  # first model then sees every thrust, not the first policy's narrow band. Seeds 0-2: J -107.7 / -110.8 / -107.6,
  # 0 unsafe training episodes, the new batch's NLL at most -9.5 / -17.3 / -25.6 (without: J -108.8 / -108.8 /
  # -109.9, 281 / 0 / 57 unsafe episodes, NLL up to 1667.9 on seed 0, in the velocities)
  init_random_batches: 3
  networks:
    policy_features: body_frame   # position, velocity and gravity also in the body frame (sbrl.control.BodyFrameFeatures)
    # the world model (README, results: rocket): r_dot = v and the quaternion's turn as the drift's prior, a
    # drift MLP of width 256 (it halves the velocities' NLL gap offline) and inputs normalised by S's box.
    # Seeds 0-2 with all of this: J -108.8 / -108.8 / -109.9, 100% safe, bounds 98.5% (the PD: -119.8;
    # width 128, data normalisation, 200 model steps, 8 iterations: -191.4 / -578.2 at 66% safe / -1044.1)
    model_kinematics: true
    model_hidden: 256
  barrier:
    initial_loss: log             # -log(1 - B) on S0: keeps the barrier out of saturation at B = 1
  policy:
    eta_penalty: square           # with log, the steep barrier's gradient at B ~ 0.01 swamped the return's (J -696 against -110 after 200 steps)
    state_space_weight: 10.0      # keep the runs inside S (|v| <= 10), where the barrier and its bounds are defined
    lie_states: null              # every imagined state, as in the committed runs (the subsample is measured on sde2d only)
  bound:
    loss:
      visited_weight: 0.1         # -log(1 - B) on the visited states: the retrained barrier read 1 along every landing (bounds 0)
  loop:
    policy_steps: 100
    policy_lr: 3.0e-3
    model_normalization: state_space
    model_steps: 400              # 1500 was worse on seed 0 (J -668 against -188 at the 10th iteration)
# every iteration's policy scored again under the last model: under `imagined` the first models, fitted
# on one batch, chose iteration 0 on seeds 0 and 2 of the 256-wide model (J -785 and -799)
selection:
  rule: imagined_last_model
