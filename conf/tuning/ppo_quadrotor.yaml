# @package _global_
# PPO's Adam step on quadrotor
algo:
  ppo:
    lr: 3.0e-3
