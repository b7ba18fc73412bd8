"""A quick look along the whole path before the OCP: can the arm be held still everywhere?

A motion that follows the path slowly needs, at every s, about the torque that holds the arm
still there (the gravity torque, the cups loading the tray). Where that torque exceeds a joint's
planning limit (``margin`` x tau_max) even with the best tray attitude (any wrist angles whose
tray tilt keeps the resting cups sticking, tan(tilt) <= margin mu), only a fast passage could get
by, using the velocity-dependent terms. ``plan`` asks this only after TOPP-RA found no level-tray
motion at all, so such a scenario is refused in about a second instead of letting IPOPT wander.

The wrist's joint limits are ignored here and mu is the only cone (tipping is not counted): both
only make the check more permissive, never refuse more.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.optimize import minimize

from waiter_env.robot.model import RobotModel
from waiter_env.scenario import Scenario

HOLD_GRID = 201  # s samples, ds = 0.005
HOLD_BUDGET = 25  # attitude searches at most, worst level-tray samples first


@dataclass(frozen=True)
class HoldViolation:
    """The arm cannot be held still at s: joint ``joint`` (1..6) needs ``torque_nm`` with the best
    tray attitude against ``limit_nm`` = margin x ``tau_max_nm``."""

    s: float
    joint: int
    torque_nm: float
    limit_nm: float
    tau_max_nm: float
    margin: float

    def message(self) -> str:
        return (f"infeasible limits: the torque of joint {self.joint} that holds the arm at s = {self.s:.3f} "
                f"is {self.torque_nm:.1f} N m even with the best tray attitude, above its {self.margin * 100:g} % "
                f"limit {self.limit_nm:.1f} N m (tau_max {self.tau_max_nm:g} N m); TOPP-RA finds no level-tray "
                f"motion either")


def holding_violation(scenario: Scenario, model: RobotModel, n_grid: int = HOLD_GRID,
                      budget: int = HOLD_BUDGET) -> HoldViolation | None:
    """The worst place along the path where no tray attitude lets the arm stand still, or None.

    Args:
        model: the planner's model (with the cups as payload, as ``plan`` uses it).
    """
    limit = scenario.limits.margin * np.asarray(scenario.limits.tau_max_nm, float)
    s_grid = np.linspace(0.0, 1.0, n_grid)
    q_level = np.array([_level_configuration(model, scenario, s) for s in s_grid])
    level_ratio = np.array([np.abs(model.gravity_torque(q)) / limit for q in q_level]).max(axis=1)
    cos_tilt_min = np.cos(np.arctan(scenario.limits.margin * scenario.cups.mu))
    for k in [k for k in np.argsort(-level_ratio) if level_ratio[k] > 1.0][:budget]:
        q = best_holding_attitude(model, q_level[k], limit, cos_tilt_min)
        tau = np.abs(model.gravity_torque(q))
        if np.all(tau <= limit):
            continue
        j = int(np.argmax(tau / limit))
        return HoldViolation(float(s_grid[k]), j + 1, float(tau[j]), float(limit[j]),
                             float(scenario.limits.tau_max_nm[j]), scenario.limits.margin)
    return None


def _level_configuration(model: RobotModel, scenario: Scenario, s: float) -> np.ndarray:
    q123 = model.ik_wrist(scenario.wrist_path().position(s))
    return np.concatenate([q123, model.level_tray_wrist(q123)])


def best_holding_attitude(model: RobotModel, q0: np.ndarray, limit: np.ndarray, cos_tilt_min: float) -> np.ndarray:
    """Wrist angles (with q0's arm joints) that minimise max_j |g_j(q)| / limit_j with the tray normal
    within the sticking cone (n_z >= cos_tilt_min): SLSQP with analytic gradients, from the level tray
    and from the level tray turned half way round (the tray's mass then sits on the other side)."""
    starts = [q0[3:], q0[3:] + [0.0, 0.0, np.pi]]
    best, best_ratio = q0, np.inf
    for w0 in starts:
        q = _minimise_holding_ratio(model, q0[:3], w0, limit, cos_tilt_min)
        ratio = np.max(np.abs(model.gravity_torque(q)) / limit)
        if ratio < best_ratio:
            best, best_ratio = q, ratio
    return best


def _minimise_holding_ratio(model: RobotModel, q123, w0, limit, cos_tilt_min) -> np.ndarray:
    """x = (q4, q5, q6, t): minimise t subject to -t <= g_j / limit_j <= t and the tilt cone."""
    pm, data = model.model, model.model.createData()
    full = lambda x: np.concatenate([q123, x[:3]])

    def rows(x):
        r = pin.computeGeneralizedGravity(pm, data, full(x)) / limit
        return np.concatenate([x[3] - r, x[3] + r, [_tray_normal(model, data, full(x))[2] - cos_tilt_min]])

    def rows_jacobian(x):
        q = full(x)
        dr = pin.computeGeneralizedGravityDerivatives(pm, data, q)[:, 3:] / limit[:, None]
        ones = np.ones((6, 1))
        return np.vstack([np.hstack([-dr, ones]), np.hstack([dr, ones]),
                          np.append(_tray_normal_z_gradient(model, data, q), 0.0)])

    x0 = np.append(w0, np.max(np.abs(model.gravity_torque(full(w0))) / limit))
    result = minimize(lambda x: x[3], x0, jac=lambda x: np.array([0.0, 0.0, 0.0, 1.0]), method="SLSQP",
                      constraints=[{"type": "ineq", "fun": rows, "jac": rows_jacobian}],
                      options={"maxiter": 60, "ftol": 1e-9})
    x = result.x if np.all(rows(result.x) >= -1e-6) else x0
    return full(np.append((x[:3] + np.pi) % (2 * np.pi) - np.pi, x[3]))


def _tray_normal(model: RobotModel, data, q) -> np.ndarray:
    pin.framesForwardKinematics(model.model, data, q)
    return data.oMf[model.tray_frame].rotation[:, 2].copy()


def _tray_normal_z_gradient(model: RobotModel, data, q) -> np.ndarray:
    """d n_z / d(q4, q5, q6): the tray normal n turns with each joint's world axis w_i as w_i x n."""
    n = _tray_normal(model, data, q)
    J = pin.computeFrameJacobian(model.model, data, q, model.tray_frame, pin.LOCAL_WORLD_ALIGNED)
    return np.array([np.cross(J[3:, i], n)[2] for i in range(3, 6)])
