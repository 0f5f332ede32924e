env:
  real:
    _partial_: false
    name: cartpole
    batch_size: 64
    device: ${device}
    seed: ${seed}
    process_noise: true
    overrides: {}
    _target_: sbrl.configs.make_env
  iterations: 10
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
    policy_steps: 40
    policy_batch_size: 64
    policy_lr: 0.001
    policy_grad_clip: 10.0
algo:
  name: soft_barrier
  exploration_std: 0.1
  barrier:
    pin_unsafe: false
    initial_weight: 1.0
    unsafe_weight: 1.0
    lie_weight: 1.0
    lie_margin: 0.0
    lie_tolerance: 0.0001
    adaptive_lie_weight: true
    lie_weight_growth: 1.02
    lie_weight_max: 100.0
    num_initial: 256
    num_unsafe: 256
    unsafe_loss: log
  policy:
    eta_weight: 0.3
    lie_weight: 1.0
    lie_margin: 0.0
    gamma: 1.0
    temperature: 50.0
    eta_penalty: log
  expectation:
    rule: quadrature
    max_points: 16
logger:
  exp_name: ${env.real.name}_${algo.name}_seed${seed}
  log_dir: null
  video_format: pt
  video_fps: 30
  service_backend: direct
  service_backend_options: {}
  _target_: torchrl.record.loggers.csv.CSVLogger
seed: 0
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
