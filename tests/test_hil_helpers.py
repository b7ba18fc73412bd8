"""Shared helpers of the HIL tests (no tests here): a rig with the drives on a plant, a gentle plan."""
import warnings

import numpy as np

from waiter_env.plant import PlantConfig, default_start
from waiter_env.trajectory import Trajectory, rollout

from hil.busload import BusLoadWarning
from hil.runner import HilConfig, HilRig


def gentle_plan(scenario, model, t_e=0.8, ds=0.02, n=16):
    """Rest to rest along s from 0 to ds in t_e (bang-bang jerk), the tray level: cups stay put."""
    dt = t_e / n
    u = np.zeros((n, 4))
    quarter = n // 4
    jerk = ds / (2 * (quarter * dt) ** 3)
    u[:quarter, 0], u[quarter:2 * quarter, 0] = jerk, -jerk
    u[2 * quarter:3 * quarter, 0], u[3 * quarter:, 0] = -jerk, jerk
    x0 = np.zeros(12)
    x0[1:4] = default_start(scenario)[3:]
    x_nodes = rollout(x0, u, np.full(n, dt))
    return Trajectory.from_nodes(model, scenario.wrist_path(), np.linspace(0, t_e, n + 1), x_nodes, u,
                                 scenario.plant.dt_s, {"t_e": t_e})


def make_rig(scenario, q0, config=HilConfig(), with_cups=False, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        return HilRig(scenario, config, q0, plant_config=PlantConfig(with_cups=with_cups), **kwargs)
