env:
  real:
    _partial_: false
    name: quadrotor
    batch_size: 64
    device: ${device}
    seed: ${seed}
    process_noise: true
    overrides: {}
    system: null
    _target_: sbrl.configs.make_env
  iterations: 8
algo:
  name: soft_barrier
  model: known
  exploration_std: 0.1
  barrier:
    _partial_: true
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
    initial_loss: linear
    visited_unsafe: false
    _target_: sbrl.objectives.barrier_loss.BarrierLoss
  policy:
    _partial_: true
    eta_weight: 0.3
    lie_weight: 1.0
    lie_margin: 0.0
    return_scale: null
    gamma: 1.0
    horizon: null
    temperature: 50.0
    eta_penalty: log
    lmbda: 0.95
    eta_reduction: all
    state_space_weight: 0.0
    state_space_margin: 0.0
    _target_: sbrl.objectives.policy_loss.SoftBarrierPolicyLoss
  expectation:
    rule: quadrature
    samples: 8
    max_points: 16
    max_nodes: 20
    rel_threshold: 0.05
    kappa: 1.0
    _target_: sbrl.modules.expectation.GaussianExpectation
  loop:
    model_steps: 200
    model_batch_size: 512
    model_lr: 0.001
    model_lr_decay: 0.997
    model_lr_restart: true
    model_data: state_space
    model_region_margin: 1.0
    model_normalization: data
    model_heldout_share: 0.0
    model_patience: 4
    model_member_sampling: trajectory
    model_pessimistic: false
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
    policy_bootstrap: false
    policy_initial_share: 1.0
    policy_replay_share: 0.0
    value_lr: 0.001
  networks:
    model_hidden: 128
    model_depth: 3
    model_input_clip: 6.0
    model_members: 1
    barrier_hidden: 64
    barrier_depth: 3
    barrier_pin_unsafe: false
    policy_hidden: 64
    policy_depth: 2
    policy_features: state
    value_hidden: 64
    value_depth: 2
  bound:
    model_steps: 1000
    model_batch_size: 512
    model_lr: 0.0003
    steps: 1000
    episodes: 200
    batch_size: 1024
    state_space_share: 0.25
    pin_unsafe: true
    lr_schedule: cosine
    loss:
      lie_weight: 10.0
      adaptive_lie_weight: false
    heldout_episodes: 200
    grid_per_side: 201
logger:
  exp_name: ${env.real.name}_${algo.name}_seed${seed}
  log_dir: null
  video_format: pt
  video_fps: 30
  service_backend: direct
  service_backend_options: {}
  _target_: torchrl.record.loggers.csv.CSVLogger
seed: 1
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
