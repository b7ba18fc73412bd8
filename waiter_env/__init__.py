"""waiter_env: the world of the waiter problem - robot model, path, plant, control and the env."""
from .scenario import PAPER_SCENARIO, Scenario, load_scenario

__all__ = ["PAPER_SCENARIO", "Scenario", "load_scenario"]
