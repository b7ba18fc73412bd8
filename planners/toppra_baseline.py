"""The level-tray baseline: the answer a user without free tray orientation gets.

The tray is held level along the path with its yaw as at the start relative to the arm's plane
(``RobotModel.level_tray_wrist``), so the joint path q(s) is fixed and TOPP-RA finds the
time-optimal s(t) under the joint velocity and motor torque limits, the wrist and path
acceleration limits and non-slip for every cup as a linearized (polyhedral) friction cone.

TOPP-RA cannot hold viscous friction (it is linear in s_dot, not in s_dot^2); it enters the torque
constraint as a known term from the previous solve's s_dot(s), repeated to a fixed point. Jerk is
not limited (TOPP-RA has no jerk limits), so its t_e is a lower bound for any jerk-limited
level-tray motion.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import toppra
from toppra.constraint import DiscretizationType, JointAccelerationConstraint, JointVelocityConstraint
from toppra.constraint.linear_constraint import LinearConstraint
from toppra.interpolator import AbstractGeometricPath

from waiter_env.errors import WaiterError
from waiter_env.robot.model import RobotModel
from waiter_env.robot.symbolic import SymbolicPath, SymbolicRobot, level_joint_motion
from waiter_env.scenario import Scenario
from waiter_env.trajectory import Trajectory

FRICTION_CONE_FACETS = 16


class BaselineError(WaiterError):
    """TOPP-RA found no admissible parameterization of the level-tray path."""


class LevelTrayPath(AbstractGeometricPath):
    """The joint path q(s) (6,) with the tray level, and its exact s-derivatives q'(s), q''(s)."""

    def __init__(self, model: RobotModel, wrist_path, robot: SymbolicRobot | None = None):
        robot = robot or SymbolicRobot(model)
        spath = SymbolicPath(wrist_path)
        near = model.level_tray_wrist(model.ik_wrist(wrist_path.position(0.0)))
        s, sd, sdd = ca.SX.sym("s"), ca.SX.sym("sd"), ca.SX.sym("sdd")
        q, qd, qdd = level_joint_motion(model, robot, spath, s, sd, sdd, near)
        # with sd = 1, sdd = 0 the time derivatives are the path derivatives q', q''
        self.function = ca.Function("level_path", [s], [ca.substitute(e, ca.vertcat(sd, sdd), ca.DM([1.0, 0.0]))
                                                        for e in (q, qd, qdd)])
        self.motion = ca.Function("level_motion", [s, sd, sdd], [q, qd, qdd])

    def __call__(self, path_positions, order: int = 0) -> np.ndarray:
        ss = np.atleast_1d(np.asarray(path_positions, float))
        out = np.array(self.function.map(len(ss))(ss.reshape(1, -1))[order]).T
        return out[0] if np.ndim(path_positions) == 0 else out

    def joint_motion(self, s, sd, sdd):
        """q, qd, qdd (m, 6) each for path states s, s_dot, s_ddot (m,)."""
        s, sd, sdd = (np.atleast_1d(np.asarray(v, float)).reshape(1, -1) for v in (s, sd, sdd))
        q, qd, qdd = self.motion.map(s.shape[1])(s, sd, sdd)
        return np.array(q).T, np.array(qd).T, np.array(qdd).T

    @property
    def dof(self) -> int:
        return 6

    @property
    def path_interval(self):
        return np.array([0.0, 1.0])


class PathCoefficients(LinearConstraint):
    """A toppra constraint a_i u + b_i x + c_i = w, F w <= g, from precomputed arrays (collocation).

    u = s_ddot, x = s_dot^2; a, b, c are (N+1, m), F (k, m) and g (k,) identical at every point.
    """

    def __init__(self, a, b, c, F, g):
        super().__init__()
        self.a, self.b, self.c = (np.asarray(v, float) for v in (a, b, c))
        self.F, self.g = np.asarray(F, float), np.asarray(g, float)
        self.identical = True
        self.set_discretization_type(DiscretizationType.Collocation)

    def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
        if len(gridpoints) != len(self.a):
            raise ValueError(f"coefficients for {len(self.a)} gridpoints, got {len(gridpoints)}")
        return self.a, self.b, self.c, self.F, self.g, None, None


def second_order_coefficients(w, q, q1, q2):
    """a, b, c (N+1, m) of w(q, qd, qdd) along a path, for w linear in qdd and quadratic in qd.

    With qd = q' sd and qdd = q'' sd^2 + q' sdd: w = a sdd + b sd^2 + c.
    """
    zero = np.zeros_like(q[0])
    c = np.array([w(qi, zero, zero) for qi in q])
    a = np.array([w(qi, zero, q1i) for qi, q1i in zip(q, q1)]) - c
    b = np.array([w(qi, q1i, q2i) for qi, q1i, q2i in zip(q, q1, q2)]) - c
    return a, b, c


def friction_cone_rows(n_cups: int, mu: float, facets: int = FRICTION_CONE_FACETS):
    """F, g of the inscribed polyhedral cones |f_t| <= mu f_z of every cup, f = (f_x, f_y, f_z) stacked."""
    theta = 2 * np.pi * np.arange(facets) / facets
    cone = np.column_stack([np.cos(theta), np.sin(theta), np.full(facets, -mu * np.cos(np.pi / facets))])
    block = np.vstack([cone, [0.0, 0.0, -1.0]])
    F = np.kron(np.eye(n_cups), block)
    return F, np.zeros(len(F))


@dataclass
class LevelTrayPlan:
    """TOPP-RA's s(t) along the level-tray path: piecewise constant s_ddot between gridpoints."""

    gridpoints: np.ndarray  # (N+1,) s
    sd: np.ndarray  # (N+1,) s_dot at the gridpoints, 1/s
    path: LevelTrayPath
    solve_s: float
    friction_iterations: int
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        ds = np.diff(self.gridpoints)
        self.sdd = (self.sd[1:] ** 2 - self.sd[:-1] ** 2) / (2 * ds)
        dt = 2 * ds / np.maximum(self.sd[1:] + self.sd[:-1], 1e-12)
        self.t_grid = np.concatenate([[0.0], np.cumsum(dt)])

    @property
    def t_e(self) -> float:
        return float(self.t_grid[-1])

    def sample(self, t):
        """s, s_dot, s_ddot (m,) at the times t in s (constant s_ddot within each segment)."""
        t = np.clip(np.asarray(t, float), 0.0, self.t_e)
        k = np.clip(np.searchsorted(self.t_grid, t, side="right") - 1, 0, len(self.sdd) - 1)
        tau = t - self.t_grid[k]
        sd = self.sd[k] + self.sdd[k] * tau
        return self.gridpoints[k] + self.sd[k] * tau + 0.5 * self.sdd[k] * tau**2, sd, self.sdd[k]

    def joint_trajectory(self, t):
        """q, qd, qdd (m, 6) at the times t."""
        return self.path.joint_motion(*self.sample(t))


def plan_level_tray(scenario: Scenario, model: RobotModel | None = None, n_grid: int = 800,
                    robot: SymbolicRobot | None = None, max_friction_iterations: int = 8) -> LevelTrayPlan:
    """Time-optimal s(t) along the level-tray path with TOPP-RA, at the scenario's 90 % limits.

    Raises:
        BaselineError: TOPP-RA reports no admissible parameterization (names its return code).
    """
    start = time.perf_counter()
    model = model or scenario.robot_model()
    lim, margin = scenario.limits, scenario.limits.margin
    path = LevelTrayPath(model, scenario.wrist_path(), robot)
    grid = np.linspace(0.0, 1.0, n_grid + 1)
    q, q1, q2 = path(grid, 0), path(grid, 1), path(grid, 2)

    vlim = margin * np.asarray(lim.qd_max_rad_s)
    alim = np.full(6, 1e9)
    alim[3:] = margin * lim.wrist_qdd_max_rad_s2
    base = [JointVelocityConstraint(np.column_stack([-vlim, vlim])),
            JointAccelerationConstraint(np.column_stack([-alim, alim])),
            _path_acceleration_limit(len(grid), margin * lim.s_dd_max_1_s2)]
    cups = second_order_coefficients(lambda *a: model.cup_specific_forces(*a).ravel(), q, q1, q2)
    cone = float(scenario.cups.contact_coefficients().min())  # min(mu, r / h_com): slip and tip
    F, g = friction_cone_rows(scenario.cups.count, margin * cone)
    base.append(PathCoefficients(*cups, F, g))

    a_t, b_t, c_t = second_order_coefficients(model.rigid_body_torque, q, q1, q2)
    c_t = c_t + model.friction.coulomb_nm * np.sign(q1)
    tau_lim = margin * np.asarray(lim.tau_max_nm)
    F_t = np.vstack([np.eye(6), -np.eye(6)])
    g_t = np.concatenate([tau_lim, tau_lim])

    sd = np.zeros(len(grid))
    t_prev, iterations = np.inf, 0
    for iterations in range(1, max_friction_iterations + 1):
        c_visc = c_t + model.friction.viscous_nm_s_rad * q1 * sd[:, None]  # tau_v = F_v q' s_dot
        torque = PathCoefficients(a_t, b_t, c_visc, F_t, g_t)
        solver = toppra.algorithm.TOPPRA(base + [torque], path, gridpoints=grid, solver_wrapper="seidel")
        _, sd_new, _ = solver.compute_parameterization(0.0, 0.0)
        code = solver.problem_data.return_code
        if sd_new is None or not np.all(np.isfinite(sd_new)):
            raise BaselineError(f"TOPP-RA found no level-tray parameterization: return code {code}")
        sd = np.maximum(sd_new, 0.0)
        t_e = LevelTrayPlan(grid, sd, path, 0.0, iterations).t_e
        if abs(t_e - t_prev) < 1e-5 * t_e:
            break
        t_prev = t_e
    return LevelTrayPlan(grid, sd, path, time.perf_counter() - start, iterations,
                         meta={"solver": "toppra", "n_grid": n_grid, "friction_cone_facets": FRICTION_CONE_FACETS})


def _path_acceleration_limit(n_points: int, sdd_max: float) -> PathCoefficients:
    """|s_ddot| <= sdd_max as a toppra constraint (w = s_ddot)."""
    ones, zeros = np.ones((n_points, 1)), np.zeros((n_points, 1))
    return PathCoefficients(ones, zeros, zeros, np.array([[1.0], [-1.0]]), np.array([sdd_max, sdd_max]))


NODE_DT_S = 0.002  # node spacing of the level-tray trajectories built from s(t)


def level_tray_trajectory(scenario: Scenario, model, level_path, t_e: float, sample,
                          meta: dict) -> Trajectory:
    """A Trajectory of the level-tray path for s(t) given by ``sample(t) -> (s, sd, sdd)``.

    Nodes every ``NODE_DT_S``: p = (s, q4..q6) with the wrist from the level-tray IK and its exact
    rates; the jerk of each interval is the change of p_ddot across it (eq. 22 between nodes).
    """
    n = max(2, int(np.ceil(t_e / NODE_DT_S)))
    t = np.linspace(0.0, t_e, n + 1)
    s, sd, sdd = sample(t)
    q, qd, qdd = level_path.joint_motion(s, sd, sdd)
    x = np.column_stack([s, q[:, 3:], sd, qd[:, 3:], sdd, qdd[:, 3:]])
    x[-1, 0], x[-1, 4:] = 1.0, 0.0
    u = np.diff(x[:, 8:], axis=0) / np.diff(t)[:, None]
    return Trajectory.from_nodes(model, scenario.wrist_path(), t, x, u, scenario.plant.dt_s, meta)
