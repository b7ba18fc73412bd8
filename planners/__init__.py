"""planners: deciding motion - identification, the time-optimal OCP, TOPP-RA, policies, RL.

Importing it registers the residual RL env ``WaiterResidual-v0`` (``planners.rl.residual``) with
Gymnasium, by name only (nothing heavy is imported), so that rl-zoo3's ``--gym-packages
waiter_env planners`` finds every id the project ships. A fresh interpreter that has not imported
planners makes it as ``"planners.rl.residual:WaiterResidual-v0"``.
"""
import gymnasium as _gym

RESIDUAL_ENV_ID = "WaiterResidual-v0"
RESIDUAL_MAX_STEPS = 600  # ResidualConfig.max_steps' default
PATH_ENV_ID = "WaiterPath-v0"
PATH_MAX_STEPS = 500  # PathConfig.max_steps' default

for _id, _entry, _steps in ((RESIDUAL_ENV_ID, "planners.rl.residual:WaiterResidualEnv", RESIDUAL_MAX_STEPS),
                            (PATH_ENV_ID, "planners.rl.path:WaiterPathEnv", PATH_MAX_STEPS)):
    if _id not in _gym.registry:
        _gym.register(id=_id, entry_point=_entry, max_episode_steps=_steps)
