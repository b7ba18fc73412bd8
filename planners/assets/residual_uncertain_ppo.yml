# Hyperparameters of planners/assets/residual_uncertain_ppo_waiter.zip, in RL Baselines3 Zoo's
# layout: the residual trained on the uncertain family alone (the cups' mu, mass, points and fill
# drawn from the scenario's [uncertainty] and hidden; a random true robot; the controller knows the
# nominal scenario and its ranges). PPO settings as residual_ppo.yml; the success bonus is 40, not
# 10: a cup that slips 1-10 mm ends no episode (failure_slip_m is 10 mm), so with 10 the reward
# pays less for success than for the time a slower motion costs (a first run, 250k steps over the
# randomized and uncertain families half each with the bonus at 10, learned one slower clock for
# every world: 45 % success at 3.20 s on 20 uncertain worlds of bench seed 11, its reference 40 %).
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
      success_bonus: 40.0
      failure_penalty: 30.0
      families: [uncertain]
      paper_probability: 0.3
      world_pool: 6
      new_world_probability: 0.25
