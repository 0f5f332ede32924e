# The 2-D SDE (Prajna et al. 2004): ds1 = 0.8 s2 dt, ds2 = (a - 0.3 s1^3) dt + 0.2 dW; T = 100 steps of 0.06 s.
defaults:
  - /env@real: sbrl_safe_control   # sbrl.configs.SafeControlEnvConfig, TorchRL's env config base
  - _self_

real:
  name: sde2d
  batch_size: 64            # real trajectories collected per outer iteration
  device: ${device}
  seed: ${seed}
  overrides: {}             # system constructor overrides: +env.real.overrides.noise=0.1 (the + adds a key)

iterations: 6               # the soft barrier's outer iterations: with real.batch_size, the real-data budget
                            # that the baselines' batches are sized by (algo/ppo_lag.yaml, algo/focops.yaml)
