# Quadrotor maneuver around a cylinder (13 states, rotor thrusts in [0, 12]): T = 80 steps of 0.02 s.
defaults:
  - /env@real: sbrl_safe_control   # sbrl.configs.SafeControlEnvConfig, TorchRL's env config base
  - _self_

real:
  name: quadrotor
  batch_size: 64            # real trajectories collected per outer iteration
  device: ${device}
  seed: ${seed}
  overrides: {}             # system constructor overrides: +env.real.overrides.position_noise=0.2 (the + adds a key)

iterations: 8               # the soft barrier's outer iterations: with real.batch_size, the real-data budget
                            # that the baselines' batches are sized by (algo/ppo_lag.yaml, algo/focops.yaml)
