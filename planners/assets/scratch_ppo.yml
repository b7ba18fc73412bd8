# Hyperparameters of planners/assets/ppo_waiter.zip (PPO from scratch on Waiter-v0's jerk action),
# in RL Baselines3 Zoo's layout: env_kwargs are the env's constructor arguments, env_wrapper the
# scaled observation and is_success of planners.rl.scratch_wrapper. Either trainer reads it:
#   waiter train --hyperparams planners/assets/scratch_ppo.yml --seed 0 --out logs/train_ppo
#   python -m rl_zoo3.train --algo ppo --env waiter_env/Waiter-v0 --gym-packages waiter_env planners \
#       -conf planners/assets/scratch_ppo.yml --seed 0
waiter_env/Waiter-v0:
  policy: 'MlpPolicy'
  n_envs: 2
  n_timesteps: !!float 1e5
  normalize: false
  env_wrapper: planners.rl.scratch_wrapper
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
    action_mode: jerk
    config:
      reward:
        failure_penalty: 100.0
