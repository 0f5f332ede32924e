# @package _global_
# quadrotor: PPO's Adam step 3e-3 instead of 1e-3. At 1e-3 the real J of seeds 1 and 2 was still rising at the
# last of the 160 batches (seed 1: -1210 at batch 130, -1066 at 160): -962.8 / -1066.0 / -1004.0 on seeds 0-2,
# mean -1010.9, short of the cascaded PD's -979.8. At 3e-3: -1003.4 / -950.0 / -884.9, mean -946.1 (seed 0 flat
# near -1000 from batch 80 on). Body-frame inputs at 1e-3 did not help (seed 1: -1158.3).
# results/current/quadrotor/ppo, results/experiments/quadrotor_ppo_seed*_lr1e3, ..._seed1_body_frame
algo:
  ppo:
    lr: 3.0e-3
