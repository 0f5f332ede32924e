# PPO-Lagrangian (section 6 of the method spec): OmniSafe's PPOLag defaults, the paper's constraint.
name: ppo_lag
num_envs: ${sbrl_mul:${env.real.batch_size},${env.iterations}}  # a batch = all the real trajectories the soft barrier uses
iterations: 20              # batches: 20x the soft barrier's real env steps on the same system

constraint:                 # sbrl.trainers.cmdp_stepper.Constraint
  signal: unsafe_margin     # the signed cost (safe when < 0); or cost (the 0/1 indicator)
  limit: 0.0                # the paper's PPO-L: expected per-step signed cost <= 0
  cumulative: false

multiplier:                 # sbrl.modules.LagrangeMultiplier (limit from constraint.limit)
  rule: adam                # adam | pid | gradient
  initial: 0.001
  lr: 0.035

loss:                       # sbrl.objectives.PPOLagrangianLoss
  clip_epsilon: 0.2
  entropy_coeff: 0.0
  critic_coeff: 0.5

ppo:                        # sbrl.trainers.cmdp_stepper.PPOSizes
  epochs: 10
  minibatch_size: 4096
  lr: 3.0e-4
  max_grad_norm: 0.5
  target_kl: 0.02           # KL early stop
  gamma: 0.99
  gae_lambda: 0.95

networks:                   # actor (TanhNormal) and both critics
  hidden: 64
  depth: 2
  init_scale: 0.5
