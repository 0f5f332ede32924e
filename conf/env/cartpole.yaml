# Cartpole balancing (correct, open-loop unstable physics): T = 100 steps of 0.1 s, force in [-20, 20].
defaults:
  - /env@real: sbrl_safe_control   # sbrl.configs.SafeControlEnvConfig, TorchRL's env config base
  - _self_

real:
  name: cartpole
  batch_size: 64            # real trajectories collected per outer iteration
  device: ${device}
  seed: ${seed}
  overrides: {}             # system constructor overrides, e.g. {noise: 0.1}

iterations: 10              # outer iterations of Algorithm 1

networks:
  model_hidden: 128
  model_depth: 3
  barrier_hidden: 64
  barrier_depth: 3
  policy_hidden: 64
  policy_depth: 2

loop:                       # sbrl.soft_barrier_stepper.PhaseSizes
  model_steps: 200
  model_batch_size: 512
  model_lr: 1.0e-3
  model_lr_decay: 0.997
  barrier_steps: 200
  barrier_batch_size: 512
  barrier_lr: 1.0e-3
  state_space_share: 0.25
  replay_share: 0.25
  imagined_episodes: 64
  policy_steps: 40
  policy_batch_size: 64
  policy_lr: 1.0e-3
  policy_grad_clip: 10.0
