# copied by tests/test_own_system.py to <config dir>/env/wall.yaml, as a user's own config would be
defaults:
  - /env@real: sbrl_safe_control
  - _self_
real:
  name: wall
  system:
    _target_: wall.Wall
    noise: 0.1
  batch_size: 16
  device: ${device}
  seed: ${seed}
iterations: 2
