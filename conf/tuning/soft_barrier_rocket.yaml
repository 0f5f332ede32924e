# @package _global_
# the soft barrier's loop on rocket (what differs from sde2d's defaults)
algo:
  networks:
    policy_features: body_frame   # position, velocity and gravity also in the body frame (sbrl.control.BodyFrameFeatures)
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
