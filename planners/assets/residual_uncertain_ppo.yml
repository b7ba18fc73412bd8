# Hyperparameters of planners/assets/residual_uncertain_ppo_waiter.zip, in RL Baselines3 Zoo's
# layout (residual_ppo.yml's PPO settings and reward): the residual trained over the randomized
# family (mu and the cup points told) and the uncertain one (the cups' mu, mass, points and fill
# drawn from the scenario's [uncertainty] and hidden; a random true robot; the controller knows the
# nominal scenario and its ranges), half each. It learned one slower clock for every world (t_e
# 3.20 s), not to adapt; on the bench's uncertain family it is not measurably better than its
# reference (README). A second run, the uncertain family alone with success_bonus 40 (a cup that
# slips 1-10 mm ends no episode, so the bonus is what pays for success), did worse on bench seed
# 11: 35 % success at 3.01 s against this policy's 45 % at 3.20 s and the reference's 40 % at 2.97 s.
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
