"""Playing a plan in WaiterEnv (``protocols.Policy``: ``act(obs) -> action``): the plan replay and the
dead-beat tracker that the planners' closed-loop policies (``planners.mpc``, the residual) share."""
from __future__ import annotations

import numpy as np

from ..scenario import Scenario
from ..trajectory import Trajectory, propagate, sample_chain

PATH, WRIST, TIME = slice(0, 3), slice(3, 12), -1  # blocks of WaiterEnv's observation


class PlannedTrajectoryPolicy:
    """Plays a plan's jerk sequence in WaiterEnv's "jerk" action mode.

    The plan's nodes need not fall on the env's control grid (t_e / n is rarely a multiple of
    10 ms), so each control step the policy picks the constant jerk that, followed by two more
    constant-jerk steps, would put the chain exactly on the plan's state three control steps
    ahead (the triple integrator is controllable in three steps: a dead-beat tracker). Where the
    plan's jerk is constant over the step this is exactly the plan's jerk; elsewhere it is the
    jerk that keeps the chain on the plan. After t_e it holds the plan's final state.

    Args:
        trajectory: the plan.
        control_dt_s: the env's control step, s.
        scenario: for the jerk limits that normalize the action (default: the plan's own
            scenario from its sidecar, else the paper's).
        horizon_steps: the dead-beat horizon in control steps (>= 3).
    """

    def __init__(self, trajectory: Trajectory, control_dt_s: float = 0.01, scenario: Scenario | None = None,
                 horizon_steps: int = 3):
        if horizon_steps < 3:
            raise ValueError(f"horizon_steps must be >= 3 (the chain's order), got {horizon_steps}")
        self.trajectory = trajectory
        self.control_dt_s = float(control_dt_s)
        self.horizon_steps = int(horizon_steps)
        scenario = scenario or trajectory.scenario()
        lim = scenario.limits
        self.jerk_max = lim.chain_jerk_max
        self._gain = deadbeat_gain(self.control_dt_s, self.horizon_steps)

    def plan_state(self, t_s: float) -> np.ndarray:
        """The plan's chain state (12,) at t_s (its final state after t_e)."""
        traj = self.trajectory
        t = float(np.clip(t_s, 0.0, traj.t_e))
        return sample_chain(traj.t_nodes, traj.x_nodes, traj.u, np.array([t]))[0]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Normalized jerk (4,) for the observation of WaiterEnv in jerk mode."""
        obs = np.asarray(obs, float)
        x = chain_state(obs)
        target = self.plan_state(obs[TIME] + self.horizon_steps * self.control_dt_s)
        free = propagate(x, np.zeros(4), self.horizon_steps * self.control_dt_s)
        e = (target - free).reshape(3, 4)  # rows: p, p_dot, p_ddot
        u = self._gain @ e
        return np.clip(u / self.jerk_max, -1.0, 1.0).astype(np.float32)

    def reset_options(self) -> dict:
        """``env.reset(options=...)`` that starts the env at the plan's wrist angles."""
        return {"wrist0_rad": self.trajectory.x_nodes[0, 1:4].copy()}


def chain_state(obs: np.ndarray) -> np.ndarray:
    """x = (p, p_dot, p_ddot) (12,) from the observation's path and wrist blocks."""
    path, wrist = obs[PATH], obs[WRIST]
    return np.concatenate([[path[0]], wrist[0:3], [path[1]], wrist[3:6], [path[2]], wrist[6:9]])


def deadbeat_gain(h: float, n: int) -> np.ndarray:
    """Row vector (3,): the first of n jerks (least-norm) that moves the free response's error
    e = (p, p_dot, p_ddot) of one channel to zero after n steps of length h."""
    A = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    B = np.array([h**3 / 6, h * h / 2, h])
    C = np.column_stack([np.linalg.matrix_power(A, n - 1 - i) @ B for i in range(n)])  # (3, n)
    return np.linalg.pinv(C)[0]

