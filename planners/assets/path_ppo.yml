# Hyperparameters of planners/assets/path_ppo_waiter.zip (the bench's `rl` row), in RL Baselines3
# Zoo's layout: the key is the env id, env_kwargs are WaiterPathEnv's constructor arguments
# (config: PathConfig's fields). PPO from scratch on the path: action = (the clock's rate, the
# tray's tilt gain); no planned motion. Either trainer reads it:
#   waiter train --hyperparams planners/assets/path_ppo.yml --seed 0 --out logs/train_path
#   python -m rl_zoo3.train --algo ppo --env WaiterPath-v0 --gym-packages waiter_env planners \
#       -conf planners/assets/path_ppo.yml --seed 0
WaiterPath-v0:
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
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
  env_kwargs:
    config:
      clock_s: 2.8
      rate_span: 0.5
      rate_omega: 6.0
      tilt_gain: 0.65
      tilt_gain_span: 0.35
      gain_omega: 6.0
      time_cost_per_s: 8.0
      slip_per_mm: 0.25
      stick_soft: 1.0
      stick_weight: 0.5
      success_bonus: 10.0
      failure_penalty: 30.0
      settle_s: 0.5
      paper_probability: 0.3
      world_pool: 6
      new_world_probability: 0.25
