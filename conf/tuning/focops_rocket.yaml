# @package _global_
# the paper's FOCOPS* limit on the 13-state systems
algo:
  constraint:
    limit: -200.0
