# The 2-D SDE (Prajna et al. 2004): ds1 = 0.8 s2 dt, ds2 = (a - 0.3 s1^3) dt + 0.2 dW; T = 100 steps of 0.06 s.
defaults:
  - /env@real: sbrl_safe_control   # sbrl.configs.SafeControlEnvConfig, TorchRL's env config base
  - _self_

real:
  name: sde2d
  batch_size: 64            # real trajectories collected per outer iteration
  device: ${device}
  seed: ${seed}
  overrides: {}             # system constructor overrides, e.g. {noise: 0.1}

iterations: 6              # outer iterations of Algorithm 1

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
  policy_steps: 40          # 20 left J still rising at the last iteration (seed 3: -98.7 against -68.7 with 40)
  policy_batch_size: 64
  policy_lr: 3.0e-3
  policy_grad_clip: 10.0
