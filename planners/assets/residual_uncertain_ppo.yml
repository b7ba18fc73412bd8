# Hyperparameters of planners/assets/residual_uncertain_ppo_waiter.zip, in RL Baselines3 Zoo's
# layout (as residual_ppo.yml, whose PPO settings and reward it keeps): the residual trained over
# the randomized family (mu and cup points told) and the uncertain one (the cups' mu, mass, points
# and fill drawn from the scenario's [uncertainty] and hidden; a random true robot), half each.
#   waiter train --hyperparams planners/assets/residual_uncertain_ppo.yml --seed 0 --out logs/train_residual_uncertain
WaiterResidual-v0:
  policy: 'MlpPolicy'
  n_envs: 2
  n_timesteps: !!float 2.5e5
  normalize: false
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  clip_range: 0.2
  policy_kwargs: "dict(log_std_init=-2.0, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
  env_kwargs:
    config:
      lambda_base: 1.0
      lambda_boost: 0.1
      boost_s: [0.1, 0.2]
      lambda_span: 0.35
      lambda_omega: 4.0
      theta_max_rad: 0.25
      tilt_gain_rad: 0.5
      tilt_lead_s: 0.0
      tilt_omega: 10.0
      tilt_taper_s: 0.3
      time_cost_per_s: 8.0
      slip_per_mm: 0.25
      stick_soft: 1.0
      stick_weight: 0.5
      success_bonus: 10.0
      failure_penalty: 30.0
      families: [randomized, uncertain]
      paper_probability: 0.3
      world_pool: 6
      new_world_probability: 0.25
