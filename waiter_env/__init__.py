"""waiter_env: the world of the waiter problem - robot model, path, plant, control and the env.

Importing it registers the Gymnasium environments (``waiter_env.env.waiter``, docs/env.md):

==================================  =============================================================
``waiter_env/Waiter-v0``            jerk actions on the paper's scenario
``waiter_env/Waiter-torque-v0``     torque actions plus the gravity torque
``waiter_env/WaiterRandomized-v0``  jerk actions, every episode a randomized world (as ``waiter bench``)
==================================  =============================================================

A fresh interpreter (a forkserver or spawn worker of SB3's ``SubprocVecEnv``) knows the ids only
after importing this package: make them as ``"waiter_env:waiter_env/Waiter-v0"``, whose
``waiter_env:`` prefix makes Gymnasium import it first. The ids register
``max_episode_steps`` (``MAX_EPISODE_STEPS``: ``MAX_EPISODE_S`` at the default 10 ms control
step), so that ``gym.make`` adds Gymnasium's ``TimeLimit`` and its wrappers that read the limit
(``TimeAwareObservation``) work as on Gymnasium's own envs. The env also truncates itself after
``EnvConfig.max_episode_s``; with another ``control_dt_s``, pass
``max_episode_steps=round(10 / control_dt_s)`` to ``gym.make`` as well.
"""
import gymnasium as _gym

from .lazy import exports_of as _exports_of
from .lazy import lazy_exports as _lazy_exports

ENV_ID = "waiter_env/Waiter-v0"
TORQUE_ENV_ID = "waiter_env/Waiter-torque-v0"
RANDOMIZED_ENV_ID = "waiter_env/WaiterRandomized-v0"
ENV_IDS = (ENV_ID, TORQUE_ENV_ID, RANDOMIZED_ENV_ID)
MAX_EPISODE_S = 10.0  # the time limit of every id (EnvConfig.max_episode_s)
MAX_EPISODE_STEPS = 1000  # MAX_EPISODE_S at the default 10 ms control step

_ENTRY_POINT = "waiter_env.env.waiter:WaiterEnv"
# plain-data kwargs: registering imports no simulator (WaiterEnv takes a dict for its EnvConfig)
_KWARGS = {ENV_ID: {},
           TORQUE_ENV_ID: {"action_mode": "torque", "config": {"torque_offset": "gravity"}},
           RANDOMIZED_ENV_ID: {"config": {"randomize": {}}}}

for _id, _kwargs in _KWARGS.items():
    if _id not in _gym.registry:
        _gym.register(id=_id, entry_point=_ENTRY_POINT, kwargs=_kwargs, max_episode_steps=MAX_EPISODE_STEPS)

# the scenario's names load on first use: ``import waiter_env.errors`` imports no SciPy
_EXPORTS = _exports_of({".scenario": ("PAPER_SCENARIO", "Scenario", "load_scenario")})
__getattr__ = _lazy_exports(__name__, _EXPORTS)
__all__ = ["ENV_ID", "ENV_IDS", "MAX_EPISODE_S", "PAPER_SCENARIO", "RANDOMIZED_ENV_ID", "TORQUE_ENV_ID",
           "Scenario", "load_scenario"]
