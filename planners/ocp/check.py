"""Post-check of a planned motion on the dense plant grid, with the numpy (Pinocchio) model.

Every constraint family is reported as its largest value divided by its planning limit (90 % of
the physical one, and 0.9 mu for the cups), so <= 1 means satisfied. Also: the fraction of the
motion where a torque, joint-velocity or non-slip constraint is within 5 % of its limit (the
paper's sign of time-optimality), the tray's tilt and the cups' speeds and accelerations.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from waiter_env.robot.model import RobotModel, stick_ratios
from waiter_env.scenario import Scenario

ACTIVE_WITHIN = 0.05


def node_times(t_e: float, n: int) -> np.ndarray:
    """Equidistant shooting-node times (n+1,) from 0 to t_e, s."""
    return np.linspace(0.0, float(t_e), n + 1)


def cup_motion(model: RobotModel, q, qd, qdd):
    """Cup speeds and accelerations (m, n_cups) in the base frame, m/s and m/s^2, and tray tilt (m,) rad."""
    pm, data = model.model, model.model.createData()
    frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    velocity, acceleration, tilt = [], [], []
    for qi, qdi, qddi in zip(q, qd, qdd):
        pin.forwardKinematics(pm, data, qi, qdi, qddi)
        pin.updateFramePlacements(pm, data)
        for f in model.cup_frames:
            velocity.append(pin.getFrameVelocity(pm, data, f, frame).linear)
            acceleration.append(pin.getFrameClassicalAcceleration(pm, data, f, frame).linear)
        tilt.append(data.oMf[model.tray_frame].rotation[2, 2])
    shape = (len(tilt), len(model.cup_frames))
    speed = np.linalg.norm(np.reshape(velocity, shape + (3,)), axis=-1)
    accel = np.linalg.norm(np.reshape(acceleration, shape + (3,)), axis=-1)
    return speed, accel, np.arccos(np.clip(tilt, -1.0, 1.0))


def check_trajectory(scenario: Scenario, model: RobotModel, t, q, qd, qdd, x, u, mu: float | None = None,
                     figures: bool = True, figure_model: RobotModel | None = None) -> dict:
    """Constraint ratios and figures of merit of a motion sampled on the dense grid t (m,).

    Args:
        q, qd, qdd: (m, 6) joint motion; x: (m, 12) chain states (s_ddot is x[:, 8]);
        u: (n, 4) jerks or None (TOPP-RA has none); mu: each cup's cone coefficient, scalar or
            (n_cups,) (default: the scenario's min(mu, r / h_com), slip and tip in one cone).
        figures: also the tray's tilt and the cups' speeds and accelerations (a third of the time);
            without them only the ratios, ``max_ratio``, ``active_fraction`` and ``series``.
        figure_model: the model whose cup points the figures are taken at (default ``model``; the
            robust plan checks its cones at 32 corner points and reports the 4 cups' figures).
    """
    lim, margin = scenario.limits, scenario.limits.margin
    mu = scenario.cups.contact_coefficients() if mu is None else np.asarray(mu, float)
    tau = model.inverse_dynamics(q, qd, qdd)
    forces = np.array([model.cup_specific_forces(*k) for k in zip(q, qd, qdd)])
    r_qd = np.abs(qd) / (margin * np.asarray(lim.qd_max_rad_s))
    r_tau = np.abs(tau) / (margin * np.asarray(lim.tau_max_nm))
    r_cup = stick_ratios(forces, margin * mu)
    r_wrist_acc = np.abs(qdd[:, 3:]) / (margin * lim.wrist_qdd_max_rad_s2)
    r_s_acc = np.abs(x[:, 8]) / (margin * lim.s_dd_max_1_s2)
    family = {"joint_velocity": r_qd.max(0), "torque": r_tau.max(0), "non_slip": r_cup.max(0),
              "wrist_acceleration": r_wrist_acc.max(0)}
    ratio = {"joint_velocity": float(r_qd.max()), "torque": float(r_tau.max()),
             "non_slip": float(r_cup.max()),
             "acceleration": float(max(r_wrist_acc.max(), r_s_acc.max())),
             "joint_velocity_per_joint": r_qd.max(0).tolist(), "torque_per_joint": r_tau.max(0).tolist(),
             "non_slip_per_cup": r_cup.max(0).tolist(),
             "joint_position": float(_position_ratio(model, q))}
    if u is not None:
        u_lim = margin * lim.chain_jerk_max
        ratio["jerk"] = float((np.abs(u) / u_lim).max())
    families = ("joint_velocity", "torque", "non_slip", "acceleration", "jerk")
    worst = max(ratio[k] for k in families if k in ratio)
    active = np.max(np.column_stack([r_qd, r_tau, r_cup]), axis=1) >= 1.0 - ACTIVE_WITHIN
    out = {"constraint_ratio": ratio, "node_family_ratios": family, "max_ratio": float(worst),
           "active_fraction": float(_time_fraction(t, active)),
           "series": {"t": t, "tau": tau, "forces": forces, "r_cup": r_cup}}
    if figures:
        speed, accel, tilt = cup_motion(figure_model or model, q, qd, qdd)
        out.update({"tilt_max_deg": float(np.degrees(tilt.max())),
                    "tilt_end_deg": [float(np.degrees(tilt[0])), float(np.degrees(tilt[-1]))],
                    "cup_v_max_m_s": float(speed.max()), "cup_a_max_m_s2": float(accel.max())})
        out["series"]["tilt"] = tilt
    return out


def _position_ratio(model: RobotModel, q) -> float:
    """How far into its range the worst joint goes: 1 = at a position limit (|q - mid| / half range)."""
    mid = (model.q_max_rad + model.q_min_rad) / 2
    half = (model.q_max_rad - model.q_min_rad) / 2
    return float((np.abs(q - mid) / half).max())


def _time_fraction(t: np.ndarray, flag: np.ndarray) -> float:
    """Fraction of [t_0, t_end] where flag holds, each sample standing for its grid cell."""
    dt = np.diff(t)
    return float(np.sum(dt * flag[:-1]) / np.sum(dt)) if len(dt) else 0.0
