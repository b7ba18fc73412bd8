"""The robot's model in Pinocchio, built from the same URDF the plant loads.

Kinematics of the wrist centre W, the tray frame E and the cup points; the analytic wrist-centre
IK (eq. 13) and the wrist angles for a tray orientation; inverse dynamics with joint friction;
and the joint-torque regressor with friction columns (eq. 1).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import UnreachableError
from .description import TRAY_LINK, urdf_path
from .friction import JointFriction
from .wrist_ik import ArmGeometry, IKConfig, elbow_cosine, ik_acceleration, ik_position, ik_velocity

N_JOINTS = 6
N_LINK_PARAMS = 10  # [m, m c, I] per body, pinocchio's toDynamicParameters order
WRIST_FRAME = "wrist_center"
_AXES = ("RZ", "RY", "RY", "RZ", "RY", "RZ")


class RobotModel:
    """Pinocchio model of the arm with its tray.

    Args:
        urdf: path or assets-relative name of the URDF.
        friction: the joint friction that ``inverse_dynamics`` adds (none if omitted).
        ik_config: the shoulder/elbow branch of the wrist-centre IK.
        cup_positions_m: (n_cups, 3) cup points in E, for ``cup_positions`` and
            ``cup_specific_forces``.
        gravity_m_s2: gravity along -z of the base frame.
    """

    def __init__(self, urdf: str | Path = "rx130l.urdf", friction: JointFriction | None = None,
                 ik_config: IKConfig = IKConfig(), cup_positions_m=np.zeros((0, 3)),
                 gravity_m_s2: float = 9.81):
        self.urdf = urdf_path(str(urdf))
        self.model = pin.buildModelFromUrdf(str(self.urdf))
        self.model.gravity.linear = np.array([0.0, 0.0, -gravity_m_s2])
        self._gravity_I = self.model.gravity.linear.copy()  # read once: each read goes through pinocchio's bindings
        self.data = self.model.createData()
        self.friction = friction if friction is not None else JointFriction.zero(N_JOINTS)
        self.ik_config = ik_config
        self.geometry = arm_geometry(self.model)
        self.tray_frame = self.model.getFrameId(TRAY_LINK)
        self.wrist_frame = self._add_frame(WRIST_FRAME, 5, pin.SE3.Identity())
        tray = self.model.frames[self.tray_frame]
        self.R_6E = tray.placement.rotation.copy()
        self.cup_frames = [
            self._add_frame(f"cup_{i + 1}", tray.parentJoint, tray.placement * pin.SE3(np.eye(3), np.asarray(p)))
            for i, p in enumerate(np.atleast_2d(cup_positions_m))
        ]
        self.data = self.model.createData()
        self.q_min_rad = self.model.lowerPositionLimit.copy()
        self.q_max_rad = self.model.upperPositionLimit.copy()
        self.qd_max_rad_s = self.model.velocityLimit.copy()
        self.tau_max_nm = self.model.effortLimit.copy()

    def _add_frame(self, name: str, joint: int, placement: pin.SE3) -> int:
        frame = pin.Frame(name, joint, placement, pin.FrameType.OP_FRAME)
        return self.model.addFrame(frame)

    # --- kinematics -------------------------------------------------------------------------
    def forward(self, q: np.ndarray) -> None:
        """Update all joint and frame placements for the configuration q (6,)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))

    def wrist_position(self, q: np.ndarray) -> np.ndarray:
        """Wrist centre W in the base frame, (3,) m."""
        self.forward(q)
        return self.data.oMf[self.wrist_frame].translation.copy()

    def tray_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tray frame E: rotation R_IE (3, 3) and origin (3,) m in the base frame."""
        self.forward(q)
        oMe = self.data.oMf[self.tray_frame]
        return oMe.rotation.copy(), oMe.translation.copy()

    def cup_positions(self, q: np.ndarray) -> np.ndarray:
        """Cup points in the base frame, (n_cups, 3) m."""
        self.forward(q)
        return np.array([self.data.oMf[f].translation for f in self.cup_frames]).reshape(-1, 3)

    def ik_wrist(self, r, rd=None, rdd=None):
        """Analytic IK of the wrist centre (eq. 13) and its first and second time derivatives.

        Args:
            r: (3,) wrist-centre position in m; rd (3,) m/s and rdd (3,) m/s^2 optional.
        Returns:
            q123 (3,) rad, and qd123 (3,) rad/s and qdd123 (3,) rad/s^2 when rd, rdd are given.
        Raises:
            UnreachableError: the point is out of reach or needs q1..q3 beyond their limits.
        """
        r = np.asarray(r, float)
        self.check_reachable(r)
        q = np.array(ik_position(self.geometry, r, self.ik_config))
        if rd is None:
            return q
        qd = np.array(ik_velocity(self.geometry, q, r, np.asarray(rd, float), self.ik_config))
        if rdd is None:
            return q, qd
        qdd = np.array(ik_acceleration(self.geometry, q, qd, r, rd, np.asarray(rdd, float), self.ik_config))
        return q, qd, qdd

    def check_reachable(self, r: np.ndarray) -> None:
        """Raise UnreachableError unless the wrist centre r (3,) m is reachable within limits."""
        if not np.all(np.isfinite(r)):
            raise UnreachableError(f"wrist centre {_fmt(r)} m is not a finite point")
        c3 = elbow_cosine(self.geometry, r)
        if not abs(c3) <= 1.0 or np.hypot(r[0], r[1]) < 1e-9:  # not: c3 is nan far out
            dist = np.linalg.norm(r - [0.0, 0.0, self.geometry.d1_m])
            raise UnreachableError(
                f"wrist centre {_fmt(r)} m is out of reach: {dist:.3f} m from the shoulder, "
                f"reach {abs(self.geometry.a2_m - self.geometry.d4_m):.3f}..{self.geometry.reach_m:.3f} m")
        q = np.array(ik_position(self.geometry, r, self.ik_config))
        bad = np.flatnonzero((q < self.q_min_rad[:3]) | (q > self.q_max_rad[:3]))
        if bad.size:
            j = bad[0]
            raise UnreachableError(
                f"wrist centre {_fmt(r)} m needs q{j + 1} = {q[j]:.3f} rad, outside its limits "
                f"[{self.q_min_rad[j]:.3f}, {self.q_max_rad[j]:.3f}]")

    def wrist_angles(self, q123: np.ndarray, R_IE: np.ndarray, near=None) -> np.ndarray:
        """q4..q6 (3,) rad that give the tray the orientation R_IE with the arm at q123.

        The wrist axes are z-y-z, so this is a ZYZ Euler decomposition on the branch the IK
        config names; q4 and q6 are unwrapped to lie within pi of ``near`` (default: the
        branch's level-tray angles).
        """
        R36 = self._arm_rotation(q123).T @ R_IE @ self.R_6E.T
        s5 = np.hypot(R36[0, 2], R36[1, 2])
        if self.ik_config.wrist == "flip":
            q = np.array([np.arctan2(R36[1, 2], R36[0, 2]), np.arctan2(s5, R36[2, 2]),
                          np.arctan2(R36[2, 1], -R36[2, 0])])
            home = np.array([np.pi, 0.0, np.pi])
        else:
            q = np.array([np.arctan2(-R36[1, 2], -R36[0, 2]), np.arctan2(-s5, R36[2, 2]),
                          np.arctan2(-R36[2, 1], R36[2, 0])])
            home = np.zeros(3)
        ref = home if near is None else np.asarray(near, float)
        q[[0, 2]] += 2 * np.pi * np.round((ref[[0, 2]] - q[[0, 2]]) / (2 * np.pi))
        return q

    def level_tray_wrist(self, q123: np.ndarray) -> np.ndarray:
        """q4..q6 that keep the tray level with its x axis in the arm's plane, pointing outward."""
        c, s = np.cos(q123[0]), np.sin(q123[0])
        return self.wrist_angles(q123, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))

    def _arm_rotation(self, q123: np.ndarray) -> np.ndarray:
        q = np.concatenate([q123, np.zeros(3)])
        pin.forwardKinematics(self.model, self.data, q)
        return (self.data.oMi[3] * self.model.jointPlacements[4]).rotation

    # --- dynamics ---------------------------------------------------------------------------
    def rigid_body_torque(self, q, qd, qdd) -> np.ndarray:
        """pin.rnea: the rigid-body motor torques (6,) N m, without friction."""
        return pin.rnea(self.model, self.data, np.asarray(q, float), np.asarray(qd, float),
                        np.asarray(qdd, float)).copy()

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """Motor torques N m, rnea plus the joint friction, for one state (6,) or a batch (k, 6)."""
        q, qd, qdd = (np.asarray(a, float) for a in (q, qd, qdd))
        if q.ndim == 1:
            return self.rigid_body_torque(q, qd, qdd) + self.friction.torque(qd)
        rnea, model, data = pin.rnea, self.model, self.data
        tau = np.array([rnea(model, data, a, b, c) for a, b, c in zip(q, qd, qdd)]).reshape(q.shape)
        return tau + self.friction.torque(qd)

    def gravity_torque(self, q) -> np.ndarray:
        """Torques (6,) N m that hold the arm still at q."""
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, float)).copy()

    def regressor(self, q, qd, qdd) -> np.ndarray:
        """Joint-torque regressor (6, 72): Y @ standard_parameters() = inverse_dynamics (eq. 1).

        Columns: 10 per body (pinocchio's toDynamicParameters order, inertia about the joint
        origin), then diag(qd) for viscous and diag(sign qd) for Coulomb friction.
        """
        qd = np.asarray(qd, float)
        Y = pin.computeJointTorqueRegressor(self.model, self.data, np.asarray(q, float), qd,
                                            np.asarray(qdd, float))
        return np.hstack([Y, np.diag(qd), np.diag(np.sign(qd))])

    def standard_parameters(self) -> np.ndarray:
        """(72,) standard parameters: per-body dynamic parameters, then viscous, then Coulomb."""
        bodies = [self.model.inertias[i].toDynamicParameters() for i in range(1, self.model.njoints)]
        return np.concatenate(bodies + [self.friction.parameters()])

    def with_parameters(self, pi: np.ndarray) -> "RobotModel":
        """A copy whose dynamics are those of the standard-parameter vector pi (72,).

        ``pi`` is laid out as ``standard_parameters()``: 10 per body, then viscous, then Coulomb.
        An identified model maps its base parameters to such a vector (identified.json's
        ``standard_equivalent``); it need not be physically consistent, rnea only needs it linear.
        """
        pi = np.asarray(pi, float)
        if pi.shape != (N_LINK_PARAMS * N_JOINTS + 2 * N_JOINTS,):
            raise ValueError(f"expected {N_LINK_PARAMS * N_JOINTS + 2 * N_JOINTS} parameters, got {pi.shape}")
        other = RobotModel.__new__(RobotModel)
        other.__dict__.update(self.__dict__)
        other.model = self.model.copy()
        for i in range(N_JOINTS):
            other.model.inertias[i + 1] = pin.Inertia.FromDynamicParameters(
                pi[N_LINK_PARAMS * i:N_LINK_PARAMS * (i + 1)])
        other.data = other.model.createData()
        n = N_LINK_PARAMS * N_JOINTS
        other.friction = JointFriction(pi[n:n + N_JOINTS].copy(), pi[n + N_JOINTS:].copy())
        return other

    def with_cup_points(self, points_m) -> "RobotModel":
        """A copy whose cup points (``cup_frames``) are ``points_m`` (k, 3) in E instead: the
        points where ``cup_specific_forces`` is evaluated (the robust plan's worlds)."""
        other = RobotModel.__new__(RobotModel)
        other.__dict__.update(self.__dict__)
        other.model = self.model.copy()
        tray = other.model.frames[self.tray_frame]
        other.cup_frames = [
            other.model.addFrame(pin.Frame(f"cup_point_{i + 1}", tray.parentJoint,
                                           tray.placement * pin.SE3(np.eye(3), np.asarray(p, float)),
                                           pin.FrameType.OP_FRAME))
            for i, p in enumerate(np.atleast_2d(points_m))]
        other.data = other.model.createData()
        return other

    def cup_specific_forces(self, q, qd, qdd) -> np.ndarray:
        """Specific force a - g of each cup point in E, (n_cups, 3) m/s^2 (eq. 19).

        A cup sticks while sqrt(f_x^2 + f_y^2) <= mu f_z (eq. 18).
        """
        pin.forwardKinematics(self.model, self.data, np.asarray(q, float), np.asarray(qd, float),
                              np.asarray(qdd, float))
        if not self.cup_frames:
            return np.zeros((0, 3))
        # every cup frame is the tray's rotation moved to a point: one gravity in E serves them all
        R_IE = pin.updateFramePlacement(self.model, self.data, self.cup_frames[0]).rotation
        g_E = R_IE.T @ self._gravity_I
        acceleration, model, data = pin.getFrameClassicalAcceleration, self.model, self.data
        return np.array([acceleration(model, data, f, pin.LOCAL).linear for f in self.cup_frames]) - g_E


def stick_ratios(forces: np.ndarray, mu: float) -> np.ndarray:
    """|f_t| / (mu f_z) of specific forces (..., 3) in E, inf where f_z <= 0: a cup sticks while
    its ratio is <= 1 (eq. 18)."""
    ft = np.hypot(forces[..., 0], forces[..., 1])
    fz = forces[..., 2]
    return np.divide(ft, mu * fz, out=np.full(ft.shape, np.inf), where=fz > 0)


def arm_geometry(model: pin.Model) -> ArmGeometry:
    """Read d1, a2, d4 from the joint placements, checking the arm is wrist-partitioned as assumed."""
    if model.njoints - 1 != N_JOINTS:
        raise ValueError(f"expected a 6-joint arm, the URDF has {model.njoints - 1} joints")
    for i, axis in enumerate(_AXES, start=1):
        kind = model.joints[i].shortname()
        placement = model.jointPlacements[i]
        if not kind.endswith(axis):
            raise ValueError(f"joint {i} is {kind}, the analytic IK needs an {axis} joint")
        if not np.allclose(placement.rotation, np.eye(3)) or (i > 1 and not np.allclose(placement.translation[:2], 0)):
            raise ValueError(f"joint {i} is offset sideways or rotated; the analytic IK assumes neither")
    z = [model.jointPlacements[i].translation[2] for i in range(1, 7)]
    return ArmGeometry(d1_m=z[0] + z[1], a2_m=z[2], d4_m=z[3] + z[4])


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in np.ravel(v)) + ")"
