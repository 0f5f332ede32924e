# Unconstrained PPO: PPO-L's actor, critics, GAE, batches and update (algo/ppo_lag.yaml) with the
# multiplier fixed at 0, so the cost never enters the advantage (it is still measured and logged):
# what the task allows without the constraint.
defaults:
  - ppo_lag
  - _self_

name: ppo
multiplier:
  rule: fixed
  initial: 0.0
