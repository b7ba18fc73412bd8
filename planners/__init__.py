"""planners: deciding motion - identification, the time-optimal OCP, TOPP-RA, policies, RL.

Importing it registers the residual RL env ``WaiterResidual-v0`` (``planners.rl.residual``) with
Gymnasium, by name only (nothing heavy is imported), so that rl-zoo3's ``--gym-packages
waiter_env planners`` finds every id the project ships. A fresh interpreter that has not imported
planners makes it as ``"planners.rl.residual:WaiterResidual-v0"``.
"""
import gymnasium as _gym

RESIDUAL_ENV_ID = "WaiterResidual-v0"
RESIDUAL_MAX_STEPS = 600  # ResidualConfig.max_steps' default

if RESIDUAL_ENV_ID not in _gym.registry:
    _gym.register(id=RESIDUAL_ENV_ID, entry_point="planners.rl.residual:WaiterResidualEnv",
                  max_episode_steps=RESIDUAL_MAX_STEPS)
