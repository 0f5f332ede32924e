# FOCOPS* (Zhang et al. 2020, the paper's safety-oriented variant): the reference code's defaults.
name: focops
num_envs: ${sbrl_mul:${env.real.batch_size},${env.iterations}}  # a batch = all the real trajectories the soft barrier uses
iterations: 20              # batches: 20x the soft barrier's real env steps on the same system

constraint:
  signal: unsafe_margin
  limit: -60.0              # cumulative signed cost <= -60 (sde2d, cartpole); -200 on rocket and quadrotor (conf/tuning)
  cumulative: true

multiplier:                 # nu: nu <- clamp(nu + 0.01 (cost - limit), 0, 2)
  rule: gradient
  initial: 0.0
  lr: 0.01
  max_value: 2.0

loss:                       # sbrl.objectives.FOCOPSLoss
  temperature: 1.5          # lambda
  kl_bound: 0.02            # delta
  critic_coeff: 0.5

ppo:
  epochs: 10
  minibatch_size: 4096
  lr: 3.0e-4
  max_grad_norm: 0.5
  target_kl: 0.02
  gamma: 0.99
  gae_lambda: 0.95

networks:
  hidden: 64
  depth: 2
  init_scale: 0.5
