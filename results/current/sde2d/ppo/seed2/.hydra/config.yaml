env:
  real:
    _partial_: false
    name: sde2d
    batch_size: 64
    device: ${device}
    seed: ${seed}
    process_noise: true
    overrides: {}
    system: null
    _target_: sbrl.configs.make_env
  iterations: 6
algo:
  name: ppo
  num_envs: ${env.real.batch_size}
  iterations: ${sbrl_mul:20,${env.iterations}}
  constraint:
    signal: unsafe_margin
    limit: 0.0
    cumulative: false
  multiplier:
    rule: fixed
    initial: 0.0
    lr: 0.035
  loss:
    clip_epsilon: 0.2
    entropy_coeff: 0.0
    critic_coeff: 0.5
  ppo:
    epochs: 10
    minibatch_size: 256
    lr: 0.001
    max_grad_norm: 0.5
    target_kl: null
    gamma: 0.99
    gae_lambda: 0.95
    value_scale: 1.0
  networks:
    hidden: 64
    depth: 2
    init_scale: 0.5
    features: state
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
  rule: imagined
  min_safe_rate: 0.999
final:
  episodes: 500
checkpoint:
  every: 1
  file: checkpoint.pt
