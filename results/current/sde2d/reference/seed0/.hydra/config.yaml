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
  name: reference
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
checkpoint:
  every: 1
  file: checkpoint.pt
