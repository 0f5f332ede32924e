# @package _global_
# the paper's FOCOPS* limit on the 13-state systems; the body-frame inputs of conf/tuning/ppo_rocket.yaml
defaults:
  - ppo_rocket
  - _self_

algo:
  constraint:
    limit: -200.0
