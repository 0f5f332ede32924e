# @package _global_
# rocket: actor and critics read position, velocity and gravity also in the body frame, as the soft
# barrier's policy does (conf/tuning/soft_barrier_rocket.yaml). With the raw state PPO reaches J -186
# in 160 batches (-165 in 480), -109.3 with these inputs (results/experiments/ppo_rocket*, results/current/rocket/ppo).
algo:
  networks:
    features: body_frame
