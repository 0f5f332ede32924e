# @package _global_
# the paper's FOCOPS* limit on the 13-state systems; the body-frame inputs of conf/tuning/ppo_rocket.yaml
algo:
  constraint:
    limit: -200.0
  networks:
    features: body_frame
