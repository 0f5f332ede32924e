# sbrl-train: Algorithm 1 of the soft-barrier method (section 4 of the method spec) on one system.
#   sbrl-train                                   # env=sde2d algo=soft_barrier logger=csv
#   sbrl-train env=cartpole seed=1
#   sbrl-train -m seed=0,1,2 env=sde2d,cartpole  # Hydra multirun: one job (and directory) per combination
#   sbrl-train hydra.run.dir=runs/x              # rerunning in the same directory resumes its checkpoint
defaults:
  - env: sde2d              # conf/env/<system>.yaml: the real env and the run's real-data budget
  - algo: soft_barrier      # conf/algo/<method>.yaml: the method's weights, loop and network sizes, final measurement
  - logger: csv             # TorchRL's logger configs: csv (default), tensorboard, wandb; or none
  - _self_                  # this file's settings; the tuning below may refine them for one method and system
  - optional tuning: ${algo}_${env}   # conf/tuning/<algo>_<env>.yaml: a method's settings for one system

# ---- run ----
seed: 0                     # seeds everything: networks, real data, model noise, evaluations
device: cpu                 # where the envs, networks and buffers live (cpu, cuda, cuda:1, ...)
threads: 1                  # torch.set_num_threads for the run (null: torch's default)
progress: true              # tqdm bar of the trainer (s_e and eta in its description)
plots: true                 # trajectories.png, barrier.png, curves.png in the run directory
logger:                     # fields of TorchRL's CSVLoggerConfig / TensorboardLoggerConfig / WandbLoggerConfig
  exp_name: ${oc.select:env.real.name,unknown}_${algo.name}_seed${seed}   # log_dir is set to <run dir>/logs

# ---- evaluation during training (monitoring; it selects the reported policy with selection.rule=best) ----
evaluation:
  every: 1                  # evaluate every E outer iterations
  episodes: 500             # real trajectories per evaluation

# ---- the reported policy ----
selection:
  rule: imagined            # imagined (highest imagined J among iterations whose imagined s_e >= min_safe_rate: no real
                            # episode; methods without a model fall back to last) | best (the same over the real
                            # evaluations above, whose episodes then count as real steps) | last | imagined_last_model
                            # (every evaluated iteration scored again, at the end, under the last model)
  min_safe_rate: 0.999

# ---- final measurement, on fresh evaluation seeds after the selection ----
final:
  episodes: 500             # N_eval of the paper's Table 1
  threads: null             # torch threads of the final measurement (null: torch's default, every core; set 1 when
                            # a launcher runs several jobs on the same cores)

# ---- checkpoints ----
checkpoint:
  every: 1                  # iterations between checkpoints (written atomically, loaded weights_only)
  file: checkpoint.pt

hydra:
  run:
    dir: outputs/train/${oc.select:env.real.name,unknown}/${algo.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${oc.select:env.real.name,unknown}_${algo.name}_seed${seed}
  job:
    chdir: false
