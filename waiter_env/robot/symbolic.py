"""CasADi SX expressions generated from the Pinocchio model: RNEA, friction, tray and cup kinematics.

The pip wheel of pinocchio has no ``pinocchio.casadi``, so this is a spatial-algebra RNEA over the
model's joint placements, parents, joint axes and dynamic parameters (never typed-in link
constants). Motion vectors are (linear, angular) as in pinocchio; inertias are used in their
linear form pi_i = [m, m c, I_O] about the joint origin (``toDynamicParameters``), so any
standard-parameter vector works, physically consistent or not.

Also here: the wrist-centre path r_W(s) as a symbolic piecewise polynomial, the analytic IK of
q1..q3 (eq. 13) over CasADi ops, and the joint motion q, qd, qdd from the chain state
x = (p, p_dot, p_ddot), p = (s, q4, q5, q6) (eqs. 12-16, 21).
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import NamedTuple

import casadi as ca
import numpy as np
from scipy.interpolate import BSpline, PPoly

from waiter_env.robot.model import N_JOINTS, N_LINK_PARAMS, RobotModel
from waiter_env.robot.path import WristPath
from waiter_env.robot.wrist_ik import ik_acceleration, ik_position, ik_velocity

CASADI_OPS = SimpleNamespace(sin=ca.sin, cos=ca.cos, atan2=ca.atan2, acos=ca.acos, sqrt=ca.sqrt)
_AXIS = {"X": 0, "Y": 1, "Z": 2}


def skew(v):
    """Cross-product matrix [v]x of a 3-vector."""
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]), ca.horzcat(-v[1], v[0], 0))


def axis_rotation(axis: int, angle):
    """Rotation matrix about the coordinate axis 0, 1 or 2 by ``angle`` (rad)."""
    c, s = ca.cos(angle), ca.sin(angle)
    rows = {0: [[1, 0, 0], [0, c, -s], [0, s, c]],
            1: [[c, 0, s], [0, 1, 0], [-s, 0, c]],
            2: [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


def joint_axis(joint) -> np.ndarray:
    """Unit axis (3,) of a revolute pinocchio joint (RX, RY, RZ or RevoluteUnaligned)."""
    name = joint.shortname()
    if name.startswith("JointModelR") and name[-1] in _AXIS and len(name) == len("JointModelRZ"):
        axis = np.zeros(3)
        axis[_AXIS[name[-1]]] = 1.0
        return axis
    if name == "JointModelRevoluteUnaligned":
        return np.asarray(joint.axis, float)
    raise ValueError(f"the symbolic RNEA handles revolute joints only, got {name}")


def _rotation_about(axis: np.ndarray, angle):
    """Rodrigues' rotation about a unit axis (3,)."""
    for i in range(3):
        if abs(axis[i] - 1.0) < 1e-15 and np.count_nonzero(axis) == 1:
            return axis_rotation(i, angle)
    k = ca.DM(skew(ca.DM(axis)))
    return ca.DM.eye(3) + ca.sin(angle) * k + (1 - ca.cos(angle)) * (k @ k)


def _inertia_matrix(p):
    """Rotational inertia about the joint origin from [Ixx, Ixy, Iyy, Ixz, Iyz, Izz] (numbers or SX)."""
    if isinstance(p, ca.SX):
        xx, xy, yy, xz, yz, zz = (p[k] for k in range(6))
        return ca.vertcat(ca.horzcat(xx, xy, xz), ca.horzcat(xy, yy, yz), ca.horzcat(xz, yz, zz))
    xx, xy, yy, xz, yz, zz = (float(v) for v in p)
    return ca.DM([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


class Load(NamedTuple):
    """The part of the robot a parametric OCP leaves open (SX or numbers): the cup points in E
    (3, n_cups), m, and the last body's standard parameters (10,) with the tray and its payload."""

    cup_points_m: object
    last_body: object


class SymbolicRobot:
    """Symbolic kinematics and dynamics of a ``RobotModel``.

    Args:
        model: the robot; its joint placements, parents and axes give the kinematics.
        parameters: (72,) standard parameters (10 per body, viscous, Coulomb); default
            ``model.standard_parameters()``, which reflects ``with_parameters`` copies too.
    """

    def __init__(self, model: RobotModel, parameters=None):
        self.model = model
        pm = model.model
        self.parameters = np.asarray(model.standard_parameters() if parameters is None else parameters, float)
        if self.parameters.shape != (N_LINK_PARAMS * N_JOINTS + 2 * N_JOINTS,):
            raise ValueError(f"need 72 standard parameters, got shape {self.parameters.shape}")
        bad = np.flatnonzero(~np.isfinite(self.parameters))
        if bad.size:
            raise ValueError(f"standard parameter {bad[0]} is {self.parameters[bad[0]]} (a massless body "
                             f"in a pinocchio Inertia?); pass the parameter vector explicitly")
        self.parents = [int(pm.parents[i]) for i in range(1, pm.njoints)]
        self.axes = [joint_axis(pm.joints[i]) for i in range(1, pm.njoints)]
        self.placements = [(ca.DM(pm.jointPlacements[i].rotation), ca.DM(pm.jointPlacements[i].translation))
                           for i in range(1, pm.njoints)]
        self.armature = np.asarray(pm.armature, float)
        self.gravity = ca.DM(pm.gravity.linear)
        n = N_LINK_PARAMS * N_JOINTS
        self.viscous = self.parameters[n:n + N_JOINTS]
        self.coulomb = self.parameters[n + N_JOINTS:]
        self.tray_frame = self._frame(model.tray_frame)
        self.cup_frames = [self._frame(f) for f in model.cup_frames]

    def _frame(self, frame_id: int):
        frame = self.model.model.frames[frame_id]
        return int(frame.parentJoint), ca.DM(frame.placement.rotation), ca.DM(frame.placement.translation)

    def load(self) -> Load:
        """This robot's own ``Load``: its cup points in E and its last body's parameters (numbers)."""
        tray = self.model.model.frames[self.model.tray_frame].placement
        points = [(tray.inverse() * self.model.model.frames[f].placement).translation for f in self.model.cup_frames]
        last = N_JOINTS - 1
        return Load(np.array(points, float).reshape(-1, 3).T,
                    self.parameters[N_LINK_PARAMS * last:N_LINK_PARAMS * (last + 1)].copy())

    def _cup_frames(self, load: Load | None):
        """The cup frames (joint, R, p), at ``load``'s points in E if given."""
        if load is None:
            return self.cup_frames
        j, R, p = self.tray_frame
        points = load.cup_points_m
        return [(j, R, p + R @ points[:, i]) for i in range(points.shape[1])]

    def body_parameters(self, i: int, load: Load | None = None):
        """Mass, first moment m c (3,) and inertia about the joint origin (3, 3) of body i (0-based);
        the last body's from ``load`` if given."""
        if load is not None and i == N_JOINTS - 1:
            p = load.last_body
            return p[0], p[1:4], _inertia_matrix(p[4:10])
        p = self.parameters[N_LINK_PARAMS * i:N_LINK_PARAMS * (i + 1)]
        return float(p[0]), ca.DM(p[1:4]), _inertia_matrix(p[4:])

    # --- kinematics -----------------------------------------------------------------------------
    def forward(self, q, qd=None, qdd=None):
        """Joint placements and spatial motion in each joint frame, base at rest, no gravity.

        Returns a list of dicts per joint with R (3x3) and p (3,) in the base frame, and if qd/qdd
        are given the local spatial velocity (v, w) and acceleration (a, dw).
        """
        out = []
        zero = ca.SX.zeros(3)
        for i in range(len(self.parents)):
            R_pl, p_pl = self.placements[i]
            axis = self.axes[i]
            R_loc = R_pl @ _rotation_about(axis, q[i])  # placement of joint i in its parent, at q_i
            parent = out[self.parents[i] - 1] if self.parents[i] > 0 else None
            R_par = parent["R"] if parent is not None else ca.DM.eye(3)
            p_par = parent["p"] if parent is not None else ca.DM.zeros(3)
            body = {"R": R_par @ R_loc, "p": p_par + R_par @ p_pl, "R_loc": R_loc, "p_loc": p_pl}
            if qd is not None:
                v_p, w_p = (parent["v"], parent["w"]) if parent is not None else (zero, zero)
                a_p, dw_p = (parent["a"], parent["dw"]) if parent is not None else (zero, zero)
                S = ca.DM(axis)
                v_in, w_in = _motion_act_inv(R_loc, p_pl, v_p, w_p)
                a_in, dw_in = _motion_act_inv(R_loc, p_pl, a_p, dw_p)
                w = w_in + S * qd[i]
                # a_i = X a_parent + S qdd + v_i x (S qd)
                body.update(v=v_in, w=w, a=a_in + ca.cross(v_in, S * qd[i]),
                            dw=dw_in + S * qdd[i] + ca.cross(w, S * qd[i]))
            out.append(body)
        return out

    def frame_pose(self, bodies, frame):
        """Rotation R_IF (3x3) and origin (3,) of a frame (joint, R, p) in the base frame."""
        j, R, p = frame
        b = bodies[j - 1]
        return b["R"] @ R, b["p"] + b["R"] @ p

    def frame_specific_force(self, bodies, frame):
        """Classical acceleration minus gravity at a frame's origin, in that frame (eq. 19), m/s^2."""
        j, R, p = frame
        b = bodies[j - 1]
        v, w = _motion_act_inv(R, p, b["v"], b["w"])
        a, _ = _motion_act_inv(R, p, b["a"], b["dw"])
        R_IF = b["R"] @ R
        return a + ca.cross(w, v) - R_IF.T @ self.gravity

    def tray_rotation(self, q):
        """R_IE (3x3): the tray frame in the base frame."""
        return self.frame_pose(self.forward(q), self.tray_frame)[0]

    def cup_specific_forces(self, q, qd, qdd):
        """(3, n_cups) specific forces a - g of the cup points in E (eq. 19)."""
        bodies = self.forward(q, qd, qdd)
        return ca.horzcat(*[self.frame_specific_force(bodies, f) for f in self.cup_frames])

    # --- dynamics -------------------------------------------------------------------------------
    def rigid_body_torque(self, q, qd, qdd):
        """RNEA (6,) N m, equal to pin.rnea (armature included)."""
        bodies = self.forward(q, qd, qdd)
        return self._backward(bodies, q, qd, qdd)

    def _backward(self, bodies, q, qd, qdd, load: Load | None = None):
        nb = len(bodies)
        forces = []
        for i, b in enumerate(bodies):
            m, mc, I_O = self.body_parameters(i, load)
            g_loc = -(b["R"].T @ self.gravity)  # base acceleration -g, seen in the joint frame
            a = b["a"] + g_loc
            f_lin, f_ang = _inertia_times(m, mc, I_O, a, b["dw"])
            h_lin, h_ang = _inertia_times(m, mc, I_O, b["v"], b["w"])
            # f = I a + v x* (I v)
            f_lin = f_lin + ca.cross(b["w"], h_lin)
            f_ang = f_ang + ca.cross(b["w"], h_ang) + ca.cross(b["v"], h_lin)
            forces.append([f_lin, f_ang])
        tau = [None] * nb
        for i in reversed(range(nb)):
            f_lin, f_ang = forces[i]
            tau[i] = ca.dot(ca.DM(self.axes[i]), f_ang) + self.armature[i] * qdd[i]
            parent = self.parents[i]
            if parent > 0:
                R, p = bodies[i]["R_loc"], bodies[i]["p_loc"]
                fl = R @ f_lin
                forces[parent - 1][0] = forces[parent - 1][0] + fl
                forces[parent - 1][1] = forces[parent - 1][1] + R @ f_ang + ca.cross(p, fl)
        return ca.vertcat(*tau)

    def friction_torque(self, qd, smooth_rad_s: float | None = None):
        """Viscous plus Coulomb friction (6,) N m; sign(qd) becomes tanh(qd / smooth) if given."""
        sign = ca.sign(qd) if smooth_rad_s is None else ca.tanh(qd / smooth_rad_s)
        return ca.DM(self.viscous) * qd + ca.DM(self.coulomb) * sign

    def inverse_dynamics(self, q, qd, qdd, smooth_rad_s: float | None = None):
        """Motor torques (6,) N m: RNEA plus friction (eq. 11)."""
        return self.rigid_body_torque(q, qd, qdd) + self.friction_torque(qd, smooth_rad_s)

    def dynamics_and_cups(self, q, qd, qdd, smooth_rad_s: float | None = None, load: Load | None = None):
        """Motor torques (6,) and cup specific forces (3, n_cups) from one forward pass; with a
        ``load`` (e.g. SX symbols), its cup points and last body replace the model's."""
        bodies = self.forward(q, qd, qdd)
        tau = self._backward(bodies, q, qd, qdd, load) + self.friction_torque(qd, smooth_rad_s)
        cups = ca.horzcat(*[self.frame_specific_force(bodies, f) for f in self._cup_frames(load)])
        tray = self.frame_pose(bodies, self.tray_frame)[0]
        return tau, cups, tray

    # --- wrist ----------------------------------------------------------------------------------
    def arm_rotation(self, q123):
        """Rotation of joint 4's frame at q4 = 0 in the base frame: R_03 of the wrist decomposition."""
        q = ca.vertcat(q123[0], q123[1], q123[2], 0, 0, 0)
        bodies = self.forward(q)
        return bodies[3]["R"]

    def level_tray_wrist(self, q123, near):
        """q4..q6 (3,) that keep the tray level with its x axis in the arm's plane (symbolic).

        Mirrors ``RobotModel.level_tray_wrist``: a ZYZ decomposition on the IK config's wrist
        branch. q4 and q6 lie within pi of ``near`` (3,) rad, with the atan2 branch cut turned
        away from it, so the expression is smooth around the reference.
        """
        c, s = ca.cos(q123[0]), ca.sin(q123[0])
        R_IE = ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
        R36 = self.arm_rotation(q123).T @ R_IE @ ca.DM(self.model.R_6E).T
        s5 = ca.sqrt(R36[0, 2] ** 2 + R36[1, 2] ** 2)
        sign = 1.0 if self.model.ik_config.wrist == "flip" else -1.0
        near = np.asarray(near, float)
        return ca.vertcat(_atan2_near(sign * R36[1, 2], sign * R36[0, 2], near[0]),
                          ca.atan2(sign * s5, R36[2, 2]),
                          _atan2_near(sign * R36[2, 1], -sign * R36[2, 0], near[2]))


def _atan2_near(y, x, ref: float):
    """atan2(y, x) unwrapped to (ref - pi, ref + pi]."""
    c, s = np.cos(ref), np.sin(ref)
    return ref + ca.atan2(y * c - x * s, x * c + y * s)


def _motion_act_inv(R, p, v, w):
    """Spatial motion (v, w) seen in a child frame placed at (R, p) in the parent."""
    return R.T @ (v - ca.cross(p, w)), R.T @ w


def _inertia_times(m, mc, I_O, v, w):
    """Spatial inertia (about the frame origin) times the motion (v, w): (linear, angular)."""
    lin = m * v - ca.cross(mc, w)
    ang = I_O @ w + ca.cross(mc, v)
    return lin, ang


class SymbolicPath:
    """r_W(s) and its s-derivatives as CasADi expressions, from the scipy spline's polynomial pieces."""

    def __init__(self, path: WristPath):
        self.path = path
        spl = path.spline
        pieces = [PPoly.from_spline(BSpline(spl.t, spl.c[:, d], spl.k)) for d in range(spl.c.shape[1])]
        self.breaks = np.asarray(pieces[0].x, float)
        self.coefficients = np.stack([p.c for p in pieces], axis=-1)  # (degree + 1, n_intervals, 3)
        keep = np.flatnonzero(np.diff(self.breaks) > 0)
        self.intervals = [(self.breaks[k], self.coefficients[:, k, :]) for k in keep]
        self.degree = self.coefficients.shape[0] - 1

    def derivative(self, s, order: int = 0):
        """d^order r_W / ds^order at s (3,), piecewise over the spline's knot spans."""
        result = None
        for x0, c in self.intervals:  # later spans override earlier ones
            piece = self._piece(s - x0, c, order)
            result = piece if result is None else ca.if_else(s >= x0, piece, result)
        return result

    def _piece(self, ds, c, order):
        k = self.degree
        out = ca.SX.zeros(3) if isinstance(ds, ca.SX) else ca.MX.zeros(3)
        for j in range(k + 1 - order):  # power of ds in the derivative
            power = k - j
            if power < order:
                continue
            factor = np.prod(np.arange(power, power - order, -1)) if order else 1.0
            out = out + ca.DM(c[j] * factor) * ds ** (power - order)
        return out

    def kinematics(self, s, sd, sdd):
        """Wrist-centre position, velocity and acceleration (eqs. 15-16)."""
        r1 = self.derivative(s, 1)
        return self.derivative(s, 0), r1 * sd, self.derivative(s, 2) * sd**2 + r1 * sdd


def arm_joints(model: RobotModel, spath: SymbolicPath, s, sd, sdd):
    """q1..q3, their rates and accelerations (3,) each from the path state, by analytic IK (eq. 13)."""
    r, rd, rdd = spath.kinematics(s, sd, sdd)
    geom, cfg = model.geometry, model.ik_config
    q = ik_position(geom, [r[0], r[1], r[2]], cfg, CASADI_OPS)
    qd = ik_velocity(geom, q, [r[0], r[1], r[2]], [rd[0], rd[1], rd[2]], cfg, CASADI_OPS)
    qdd = ik_acceleration(geom, q, qd, [r[0], r[1], r[2]], [rd[0], rd[1], rd[2]],
                          [rdd[0], rdd[1], rdd[2]], cfg, CASADI_OPS)
    return ca.vertcat(*q), ca.vertcat(*qd), ca.vertcat(*qdd)


def joint_motion(model: RobotModel, spath: SymbolicPath, x):
    """q, qd, qdd (6,) each from the chain state x (12,) = (p, p_dot, p_ddot) (eq. 21)."""
    q123, qd123, qdd123 = arm_joints(model, spath, x[0], x[4], x[8])
    return (ca.vertcat(q123, x[1:4]), ca.vertcat(qd123, x[5:8]), ca.vertcat(qdd123, x[9:12]))


def level_joint_motion(model: RobotModel, robot: SymbolicRobot, spath: SymbolicPath, s, sd, sdd, near):
    """q, qd, qdd (6,) each along the path with the tray held level (wrist from s, chain rule).

    ``s`` must be a symbolic primitive (or an element of one); ``near`` (3,) picks the
    wrist angles' 2 pi branch, e.g. ``model.level_tray_wrist`` at the path start.
    """
    q123, qd123, qdd123 = arm_joints(model, spath, s, sd, sdd)
    wrist = robot.level_tray_wrist(q123, near)
    w1 = ca.jacobian(wrist, s)
    w2 = ca.jacobian(w1, s)
    return (ca.vertcat(q123, wrist), ca.vertcat(qd123, w1 * sd), ca.vertcat(qdd123, w2 * sd**2 + w1 * sdd))
