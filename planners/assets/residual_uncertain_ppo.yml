# Hyperparameters of planners/assets/residual_uncertain_ppo_waiter.zip, in RL Baselines3 Zoo's
# layout (residual_ppo.yml's network, reward weights and controller): the residual trained on the
# uncertain family alone (the cups' mu, mass, points and fill drawn from the scenario's
# [uncertainty] and hidden; a random true robot; the controller knows the nominal scenario, its
# reference is TOPP-RA's for mu = 0.34). Two changes made it learn (issue 28, item 3):
#   stop_slip_m 0.001: a training episode ends as a failure (failure_penalty) when a cup has slipped
#     1 mm, the bench's success limit. Without it a cup slipping 1-10 mm ended no episode, and
#     its only cost was the success bonus at the end, discounted by gamma^300 ~ 0.05; slip_per_mm
#     1.0 (was 0.25) charges the slip as it grows.
#   use_sde, sde_sample_freq 40: PPO's gSDE, noise held for 40 steps. The clock's rate passes a
#     4 rad/s filter that averages independent per-step noise away, so with plain Gaussian noise
#     PPO explored the start's rate (the first action sets it) but not the final deceleration's
#     (log_std_init -3: gSDE's noise sums over the policy's 64 features).
# It learned a slower clock for every world (t_e 3.17-3.39 s, not shorter where mu is high), which
# keeps the cups on 97.5 % of seed 37's 40 uncertain worlds against its reference's 60 % (README).
# 251,904 steps, 22 min 8 s on 2 workers (190 steps/s):
#   waiter train --hyperparams planners/assets/residual_uncertain_ppo.yml --seed 0 --out logs/train_residual_uncertain
# The bench plays it with --residual-policy planners/assets/residual_uncertain_ppo_waiter.zip.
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
  use_sde: true
  sde_sample_freq: 40
  policy_kwargs: "dict(log_std_init=-3.0, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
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
      slip_per_mm: 1.0
      stick_soft: 1.0
      stick_weight: 0.5
      success_bonus: 10.0
      failure_penalty: 30.0
      stop_slip_m: 0.001
      families: [uncertain]
      paper_probability: 0.3
      world_pool: 6
      new_world_probability: 0.25
