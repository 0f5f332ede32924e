# @package _global_
# quadrotor: the Adam step of conf/tuning/ppo_quadrotor.yaml
defaults:
  - ppo_quadrotor
  - _self_
