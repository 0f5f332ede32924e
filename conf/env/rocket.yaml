# Rocket powered landing (13 states, thrust vector in [-20, 20]^3): T = 40 steps of 0.1 s.
defaults:
  - /env@real: sbrl_safe_control   # sbrl.configs.SafeControlEnvConfig, TorchRL's env config base
  - _self_

real:
  name: rocket
  batch_size: 64            # real trajectories collected per outer iteration
  device: ${device}
  seed: ${seed}
  overrides: {}             # system constructor overrides: +env.real.overrides.position_noise=0.2 (the + adds a key)

iterations: 24              # the soft barrier's outer iterations: with real.batch_size, the real-data budget
                            # that the baselines' batches are sized by (algo/ppo_lag.yaml, algo/focops.yaml)
