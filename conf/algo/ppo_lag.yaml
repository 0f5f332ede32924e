# PPO-Lagrangian (section 6 of the method spec): OmniSafe's PPOLag defaults and the paper's constraint, except
# the batch structure (64 envs x many iterations), minibatch 256, lr 1e-3 and no KL stop.
name: ppo_lag
num_envs: ${env.real.batch_size}   # parallel envs: a batch is one soft-barrier iteration's real trajectories
iterations: ${sbrl_mul:20,${env.iterations}}  # batches: 20x the soft barrier's real env steps on the same system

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
  minibatch_size: 256
  lr: 1.0e-3
  max_grad_norm: 0.5
  target_kl: null           # KL early stop (null: every epoch runs)
  gamma: 0.99
  gae_lambda: 0.95
  value_scale: 1.0          # the critics learn returns / value_scale (advantages are put back in the signals' units)

networks:                   # actor (TanhNormal) and both critics
  hidden: 64
  depth: 2
  init_scale: 0.5
  features: state           # state | body_frame (rigid bodies: sbrl.control.BodyFrameFeatures, read by actor and critics)
