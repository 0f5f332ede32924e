# FOCOPS* (Zhang et al. 2020, the paper's safety-oriented variant): the reference code's defaults.
name: focops
num_envs: ${env.real.batch_size}   # parallel envs: a batch is one soft-barrier iteration's real trajectories
iterations: ${sbrl_mul:20,${env.iterations}}  # batches: 20x the soft barrier's real env steps on the same system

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
  minibatch_size: 4096      # the reference code's rate and KL stop, with a large minibatch
  lr: 3.0e-4
  max_grad_norm: 0.5
  target_kl: 0.02
  gamma: 0.99
  gae_lambda: 0.95
  value_scale: 1.0          # the critics learn returns / value_scale (advantages are put back in the signals' units)

networks:
  hidden: 64
  depth: 2
  init_scale: 0.5
  features: state           # state | body_frame (rigid bodies: sbrl.control.BodyFrameFeatures, read by actor and critics)
