env:
  real:
    _partial_: false
    name: rocket
    batch_size: 64
    device: ${device}
    seed: ${seed}
    process_noise: true
    overrides: {}
    _target_: sbrl.configs.make_env
  iterations: 8
  networks:
    model_hidden: 128
    model_depth: 3
    barrier_hidden: 64
    barrier_depth: 3
    policy_hidden: 64
    policy_depth: 2
  loop:
    model_steps: 200
    model_batch_size: 512
    model_lr: 0.001
    model_lr_decay: 0.997
    barrier_steps: 200
    barrier_batch_size: 512
    barrier_lr: 0.001
    state_space_share: 0.25
    replay_share: 0.25
    imagined_episodes: 64
    policy_steps: 30
    policy_batch_size: 64
    policy_lr: 0.001
    policy_grad_clip: 10.0
algo:
  name: focops
  num_envs: ${sbrl_mul:${env.real.batch_size},${env.iterations}}
  iterations: 20
  constraint:
    signal: unsafe_margin
    limit: -200.0
    cumulative: true
  multiplier:
    rule: gradient
    initial: 0.0
    lr: 0.01
    max_value: 2.0
  loss:
    temperature: 1.5
    kl_bound: 0.02
    critic_coeff: 0.5
  ppo:
    epochs: 10
    minibatch_size: 4096
    lr: 0.0003
    max_grad_norm: 0.5
    target_kl: 0.02
    gamma: 0.99
    gae_lambda: 0.95
  networks:
    hidden: 64
    depth: 2
    init_scale: 0.5
logger:
  exp_name: ${env.real.name}_${algo.name}_seed${seed}
  log_dir: null
  video_format: pt
  video_fps: 30
  service_backend: direct
  service_backend_options: {}
  _target_: torchrl.record.loggers.csv.CSVLogger
seed: 2
device: cpu
progress: false
plots: true
evaluation:
  every: 1
  episodes: 500
selection:
  rule: best
  min_safe_rate: 0.999
final:
  episodes: 500
bound:
  model_steps: 1000
  model_batch_size: 512
  model_lr: 0.0003
  steps: 1000
  episodes: 200
  batch_size: 1024
  state_space_share: 0.25
  pin_unsafe: true
  loss:
    lie_weight: 10.0
    adaptive_lie_weight: false
checkpoint:
  every: 1
  file: checkpoint.pt
