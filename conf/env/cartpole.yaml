# Cartpole balancing (correct, open-loop unstable physics): T = 100 steps of 0.1 s, force in [-20, 20].
defaults:
  - /env@real: sbrl_safe_control   # sbrl.configs.SafeControlEnvConfig, TorchRL's env config base
  - _self_

real:
  name: cartpole
  batch_size: 64            # real trajectories collected per outer iteration
  device: ${device}
  seed: ${seed}
  overrides: {}             # system constructor overrides: +env.real.overrides.noise=0.1 (the + adds a key)

iterations: 10              # the soft barrier's outer iterations: with real.batch_size, the real-data budget
                            # that the baselines' batches are sized by (algo/ppo_lag.yaml, algo/focops.yaml)
