# @package _global_
# rocket: the body-frame inputs of conf/tuning/ppo_rocket.yaml
defaults:
  - ppo_rocket
  - _self_
