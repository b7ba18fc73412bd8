"""Model-based joint control at the plant's 400 us: feed-forward (eq. 11) plus cascaded PD.

The feed-forward is the motor torque the model predicts for the desired motion,
Q_M,ff = Theta_B(q_d, qd_d, qdd_d) p_B (eq. 11), from the identified or the nominal model.
The feedback is the drives' classic cascade: a position loop (P) turns the position error into a
velocity command, and a velocity loop (P, optionally with an integral) turns the velocity error
into torque. With a P velocity loop the cascade is a PD law, tau = kv (e_v + kp e_q).

Gains scale with each joint's inertia M_ii, so that every joint gets the same closed-loop
bandwidth omega: kv = 2 zeta omega M_ii, kp = omega / (2 zeta), i.e. a stiffness M_ii omega^2.
The explicit (one step late) velocity loop is stable only while kv dt / M_ii < 2.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from .errors import WaiterError
from .robot.batch import BatchRnea
from .robot.model import RobotModel

# A position loop of 150 1/s inside a velocity loop of 600 rad/s (95 Hz), which a servo drive with a
# 400 us cycle reaches (kv dt / M_ii = 0.24, far from the stability bound 2). Joint 6 carries only
# the tray (M_66 about 0.05 kg m^2): at half this bandwidth every 0.05 N m of feed-forward error,
# a good identification's residual, costs it 0.2 mrad of tracking.
DEFAULT_BANDWIDTH_RAD_S = 300.0
DEFAULT_DAMPING = 1.0
FEEDFORWARD_KINDS = ("identified", "nominal", "none")


class ControlError(WaiterError, ValueError):
    """Gains that make the loop unstable, or a feed-forward that cannot be built."""


@dataclass(frozen=True)
class CascadedPDGains:
    """Per-joint gains of the cascaded PD (arrays of one entry per axis).

    Attributes:
        kp_pos_1_s: position loop, velocity command per position error, 1/s.
        kv_nm_s_rad: velocity loop proportional gain, N m s/rad.
        ki_vel_nm_rad: velocity loop integral gain, N m/rad (default 0: pure cascaded PD).
        integral_limit_nm: bound of the integral term's torque (anti-windup), N m (default inf).
        inertia_kg_m2: the M_ii the gains were designed for (for the stability check), kg m^2.
    """

    kp_pos_1_s: np.ndarray
    kv_nm_s_rad: np.ndarray
    ki_vel_nm_rad: np.ndarray | None = None
    integral_limit_nm: np.ndarray | None = None
    inertia_kg_m2: np.ndarray | None = None

    def __post_init__(self):
        n = np.size(self.kp_pos_1_s)
        if self.ki_vel_nm_rad is None:
            object.__setattr__(self, "ki_vel_nm_rad", np.zeros(n))
        if self.integral_limit_nm is None:
            object.__setattr__(self, "integral_limit_nm", np.full(n, np.inf))
        for name in ("kp_pos_1_s", "kv_nm_s_rad", "ki_vel_nm_rad", "integral_limit_nm", "inertia_kg_m2"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.broadcast_to(np.asarray(value, float), (n,)).copy()
            if np.any(~np.isfinite(arr) & (name != "integral_limit_nm")) or np.any(arr < 0):
                raise ControlError(f"gain {name} must be finite and >= 0, got {arr.tolist()}")
            object.__setattr__(self, name, arr)

    @classmethod
    def from_inertia(cls, inertia_kg_m2, bandwidth_rad_s=DEFAULT_BANDWIDTH_RAD_S,
                     damping: float = DEFAULT_DAMPING, integral_ratio: float = 0.0) -> "CascadedPDGains":
        """Gains for a closed-loop bandwidth omega (rad/s, scalar or per joint) and damping zeta.

        ``integral_ratio`` r > 0 adds a velocity integral with corner r*omega (ki = r omega kv).
        """
        m = np.asarray(inertia_kg_m2, float)
        w = np.broadcast_to(np.asarray(bandwidth_rad_s, float), m.shape)
        kv = 2.0 * damping * w * m
        return cls(kp_pos_1_s=w / (2.0 * damping), kv_nm_s_rad=kv,
                   ki_vel_nm_rad=integral_ratio * w * kv, inertia_kg_m2=m)

    @classmethod
    def for_model(cls, model: RobotModel, q, **kwargs) -> "CascadedPDGains":
        """Gains from the joint-space inertia diagonal M_ii(q) of ``model`` (``from_inertia`` kwargs)."""
        m_ii = np.diag(pin.crba(model.model, model.data, np.asarray(q, float))).copy()
        return cls.from_inertia(m_ii, **kwargs)

    @property
    def stiffness_nm_rad(self) -> np.ndarray:
        """Equivalent position stiffness kv * kp, N m/rad."""
        return self.kv_nm_s_rad * self.kp_pos_1_s

    def axis(self, j: int) -> "CascadedPDGains":
        """The gains of joint j alone (arrays of length 1), e.g. for one drive."""
        pick = lambda a: None if a is None else a[j:j + 1]
        return CascadedPDGains(pick(self.kp_pos_1_s), pick(self.kv_nm_s_rad), pick(self.ki_vel_nm_rad),
                               pick(self.integral_limit_nm), pick(self.inertia_kg_m2))

    def scaled(self, factor: float) -> "CascadedPDGains":
        """The same loop shape with every torque gain multiplied by factor."""
        return replace(self, kv_nm_s_rad=self.kv_nm_s_rad * factor, ki_vel_nm_rad=self.ki_vel_nm_rad * factor)

    def check_stable(self, dt_s: float) -> None:
        """Raise ControlError if the discrete loop at dt_s is unstable (kv dt / M_ii >= 2)."""
        if self.inertia_kg_m2 is None:
            return
        ratio = self.kv_nm_s_rad * dt_s / self.inertia_kg_m2
        bad = np.flatnonzero(ratio >= 2.0)
        if bad.size:
            j = int(bad[0])
            raise ControlError(f"joint {j + 1}: kv dt / M_ii = {ratio[j]:.2f} >= 2 (kv = "
                               f"{self.kv_nm_s_rad[j]:.3g} N m s/rad, M_ii = {self.inertia_kg_m2[j]:.3g} "
                               f"kg m^2, dt = {dt_s} s): the velocity loop would be unstable")


def default_gains(model: RobotModel, q0, dt_s: float) -> CascadedPDGains:
    """The defaults: bandwidth DEFAULT_BANDWIDTH_RAD_S, critically damped, at the inertia of q0;
    checked at dt_s."""
    gains = CascadedPDGains.for_model(model, q0)
    gains.check_stable(dt_s)
    return gains


class CascadedPD:
    """The cascaded PD law, vectorised over axes; one call per control period dt_s.

    ``torque(q_ref, qd_ref, q, qd)`` (arrays of the gains' length) returns the feedback torque
    kv (qd_ref + kp (q_ref - q) - qd) + integral, N m. The integral (if ki > 0) accumulates the
    velocity-loop error times dt_s and is clamped at +-integral_limit_nm.
    """

    def __init__(self, gains: CascadedPDGains, dt_s: float):
        gains.check_stable(dt_s)
        self.gains = gains
        self.dt_s = float(dt_s)
        self._kp, self._kv, self._ki = gains.kp_pos_1_s, gains.kv_nm_s_rad, gains.ki_vel_nm_rad
        self._lim = gains.integral_limit_nm
        self._use_integral = bool(np.any(self._ki > 0))
        self._k_q = self._kv * self._kp  # block_law's position gain
        self.integral_nm = np.zeros_like(self._kp)

    def reset(self) -> None:
        self.integral_nm = np.zeros_like(self._kp)

    def torque(self, q_ref, qd_ref, q, qd) -> np.ndarray:
        e_v = qd_ref + self._kp * (q_ref - q) - qd
        if not self._use_integral:
            return self._kv * e_v
        self.integral_nm = np.clip(self.integral_nm + self._ki * e_v * self.dt_s, -self._lim, self._lim)
        return self._kv * e_v + self.integral_nm

    def block_law(self, q_ref, qd_ref, tau_ff):
        """For a block of references (k, 6) without integral action: (offset (k, 6), K_q, K_qd) with
        tau_ff[i] + torque(q_ref[i], qd_ref[i], q, qd) = offset[i] - K_q q - K_qd qd, or None if
        the loop has an integral (then call ``torque`` step by step)."""
        if self._use_integral:
            return None
        return tau_ff + self._kv * (qd_ref + self._kp * q_ref), self._k_q, self._kv


class FeedForward:
    """Motor torques for a desired motion from a model, eq. (11); ``model=None`` gives zeros.

    For the identified model the rnea of its standard-equivalent parameters plus friction equals
    Theta(q, qd, qdd) @ pi exactly (the regressor is linear in pi), and is faster to evaluate.
    """

    def __init__(self, model: RobotModel | None):
        self.model = model
        self._batch = BatchRnea(model.model) if model is not None else None

    def torque(self, q, qd, qdd) -> np.ndarray:
        """(k, 6) N m for desired (k, 6) q rad, qd rad/s, qdd rad/s^2."""
        if self.model is None:
            return np.zeros(np.shape(np.atleast_2d(q)))
        q = np.asarray(q, float)
        if q.ndim == 2 and len(q) and self._batch.available:  # the loop's torques in one call
            qd = np.asarray(qd, float)
            return self._batch(q, qd, np.asarray(qdd, float)) + self.model.friction.torque(qd)
        return np.atleast_2d(self.model.inverse_dynamics(q, qd, qdd))


def feedforward_model(nominal: RobotModel, kind: str, identified_path=None, cups=None) -> RobotModel | None:
    """The model behind the feed-forward ``kind`` ("identified", "nominal" or "none").

    ``cups`` (a ``scenario.CupSpec``) adds the cups to the tray as a rigid payload
    (``with_cup_payload``): neither the URDF nor an identification run without cups knows them.
    """
    if kind not in FEEDFORWARD_KINDS:
        raise ControlError(f"unknown feed-forward {kind!r} (known: {', '.join(FEEDFORWARD_KINDS)})")
    if kind == "none":
        return None
    if kind == "nominal":
        model = nominal
    elif identified_path is None:
        raise ControlError("feed-forward 'identified' needs an identified model file (--model)")
    else:
        from .robot.identified import identified_model
        model = identified_model(nominal, identified_path)
    return model if cups is None else with_cup_payload(model, cups)


def with_cup_payload(model: RobotModel, cups) -> RobotModel:
    """A copy of ``model`` whose last link carries the cups (solid cylinders of the scenario's
    mass, radius and height at the model's cup points): while they stick they load the tray as
    a rigid payload. Added to the standard parameters, linear like eq. (1), so it works for
    identified parameter vectors that are not physically consistent, too."""
    m, inertia = cups.mass_kg, np.diag(cups.inertia_diag_kg_m2)
    pi = model.standard_parameters()
    last = model.model.njoints - 1
    for f in model.cup_frames:
        frame = model.model.frames[f]
        if frame.parentJoint != last:
            raise ControlError(f"cup frame {frame.name} is not on the last joint")
        cup = frame.placement.act(pin.Inertia(m, np.zeros(3), inertia))
        pi[10 * (last - 1):10 * last] += cup.toDynamicParameters()
    return model.with_parameters(pi)
