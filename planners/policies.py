"""``PlannedTrajectoryPolicy``: plays a plan in WaiterEnv; it lives in ``waiter_env.env.policies``."""
from waiter_env.env.policies import PlannedTrajectoryPolicy

__all__ = ["PlannedTrajectoryPolicy"]
