"""The joint reference of one control step in jerk mode: q, qd, qdd (k, 6) at the inner times.

q4..q6 are the chain's own (exact). q1..q3 follow from the wrist-centre IK (eq. 13, with the
rates of eqs. 15-16) evaluated at the step's two ends with scalar math (the same formulas of
``wrist_ik``, through their ``ops`` namespace), and a quintic Hermite polynomial in between that
matches position, rate and acceleration at both ends. Within a step the jerk is constant, so the
motion is analytic there and the interpolation error is of order h^6 q^(6) / 46080: about 1e-12
rad at h = 10 ms for the paper's plan (tests/waiter_env/test_env.py compares it with the IK at every sample).
Near the ends of the path, where s is pinned, it falls back to the IK at every sample.
"""
from __future__ import annotations

import bisect
import math
from types import SimpleNamespace

import numpy as np

from ..robot.model import RobotModel
from ..robot.path import WristPath
from ..robot.wrist_ik import elbow_cosine, ik_acceleration, ik_position, ik_velocity
from ..trajectory import joint_trajectory, path_out_of_reach

MATH_OPS = SimpleNamespace(sin=math.sin, cos=math.cos, atan2=math.atan2, acos=math.acos, sqrt=math.sqrt)
# quintic Hermite basis in tau = t/h, coefficients of tau^0..tau^5 for (p0, h v0, h^2 a0, p1, h v1, h^2 a1)
_BASIS = np.array([[1, 0, 0, -10, 15, -6], [0, 1, 0, -6, 8, -3], [0, 0, 0.5, -1.5, 1.5, -0.5],
                   [0, 0, 0, 10, -15, 6], [0, 0, 0, -4, 7, -3], [0, 0, 0, 0.5, -1, 0.5]], float)


def hermite_matrices(t_s: np.ndarray, h_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k, 6) each: value, first and second time derivative of the six basis polynomials at t_s."""
    tau = np.asarray(t_s, float) / h_s
    powers = tau[:, None] ** np.arange(6)
    d1 = np.column_stack([np.zeros_like(tau)] + [i * tau ** (i - 1) for i in range(1, 6)])
    d2 = np.column_stack([np.zeros_like(tau)] * 2 + [i * (i - 1) * tau ** (i - 2) for i in range(2, 6)])
    return powers @ _BASIS.T, d1 @ _BASIS.T / h_s, d2 @ _BASIS.T / h_s**2


class PathPieces:
    """r_W(s) of a WristPath as its polynomial pieces (Taylor coefficients at each knot, exact
    for a spline): one point's r, r_dot, r_ddot (eqs. 15-16) by Horner's scheme in floats,
    cheaper than three spline calls."""

    def __init__(self, path: WristPath):
        spline, k = path.spline, path.degree
        knots = np.unique(spline.t[(spline.t >= 0.0) & (spline.t <= 1.0)])
        self.breaks = knots
        mid = 0.5 * (knots[:-1] + knots[1:])  # derivatives from inside each piece, then moved to its start
        self.coeffs = np.array([[spline(m_s, nu=m) for m in range(k + 1)] for m_s in mid])  # (n, k+1, 3)
        fact = np.array([math.factorial(m) for m in range(k + 1)], float)
        shift = knots[:-1] - mid  # Taylor series about mid, re-expanded at the piece's start
        self.coeffs = np.array([_taylor_shift(c / fact[:, None], d) for c, d in zip(self.coeffs, shift)])
        # per piece and coordinate, highest power first, as Python floats
        self._lists = [[piece[::-1, j].tolist() for j in range(3)] for piece in self.coeffs]
        self._breaks = self.breaks.tolist()

    def kinematics(self, s: float, sd: float, sdd: float):
        """Lists (3,) r m, r_dot m/s, r_ddot m/s^2 at s (clipped to [0, 1] like WristPath)."""
        s = min(max(s, 0.0), 1.0)
        i = min(bisect.bisect_right(self._breaks, s) - 1, len(self._lists) - 1)
        d, r, rd, rdd = s - self._breaks[i], [], [], []
        for c in self._lists[i]:  # Horner for the value and two derivatives, per coordinate
            p = dp = ddp = 0.0
            for cm in c:
                ddp = ddp * d + 2.0 * dp
                dp = dp * d + p
                p = p * d + cm
            r.append(p)
            rd.append(dp * sd)
            rdd.append(ddp * sd * sd + dp * sdd)
        return r, rd, rdd


def _taylor_shift(c: np.ndarray, d: float) -> np.ndarray:
    """Coefficients (k+1, 3) of sum_m c_m (x - a)^m re-expanded about a + d, ascending powers."""
    k = len(c) - 1
    return np.array([sum(math.comb(m, j) * c[m] * d ** (m - j) for m in range(j, k + 1)) for j in range(k + 1)])


class BlockReference:
    """Joint references for blocks of chain states sampled at ``t_s`` within a step of ``h_s``."""

    def __init__(self, model: RobotModel, path: WristPath, t_s: np.ndarray, h_s: float):
        self.model, self.path, self.h_s = model, path, float(h_s)
        self._basis = np.stack(hermite_matrices(t_s, h_s))  # (3, k, 6)
        self._scale = np.array([1.0, h_s, h_s**2, 1.0, h_s, h_s**2])[:, None]
        self._cache: tuple[list[float], np.ndarray] | None = None  # the last point (x as floats) and its IK
        self._path = PathPieces(path)

    def arm_point(self, x: np.ndarray) -> np.ndarray:
        """(3, 3): rows q123 rad, qd123 rad/s, qdd123 rad/s^2 for one chain state x (12,)."""
        key = x.tolist()  # a step starts where the last one ended: equal floats, the same IK
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        r, rd, rdd = self._path.kinematics(key[0], key[4], key[8])
        geom, cfg = self.model.geometry, self.model.ik_config
        if abs(elbow_cosine(geom, r, MATH_OPS)) > 1.0 or math.hypot(r[0], r[1]) < 1e-9:
            raise path_out_of_reach(float(x[0]), r)
        q = ik_position(geom, r, cfg, MATH_OPS)
        qd = ik_velocity(geom, q, r, rd, cfg, MATH_OPS)
        out = np.array([q, qd, ik_acceleration(geom, q, qd, r, rd, rdd, cfg, MATH_OPS)])
        self._cache = (key, out)
        return out

    def joints(self, xs: np.ndarray, x_end: np.ndarray):
        """q, qd, qdd (k, 6) at the samples xs (k, 12) of a step that ends in x_end (12,)."""
        s = xs[:, 0].tolist()
        if min(s) < 0.0 or max(s) > 1.0 or not 0.0 <= x_end[0] <= 1.0:
            return joint_trajectory(self.model, self.path, _at_path_ends(xs))
        start = self.arm_point(xs[0])
        end = self.arm_point(x_end)
        coeffs = np.concatenate([start, end]) * self._scale  # (6, 3), the basis order
        arm = self._basis @ coeffs  # (3, k, 3): q, qd, qdd of joints 1-3, one product per derivative
        # the chain's own q4..q6: x is (s, q4..q6) and then their rates and accelerations
        wrist = xs.reshape(len(xs), 3, 4)[:, :, 1:].transpose(1, 0, 2)
        out = np.concatenate([arm, wrist], axis=2)
        return out[0], out[1], out[2]


def _at_path_ends(xs: np.ndarray) -> np.ndarray:
    """Chain states with s beyond [0, 1] (within the margin) pinned to the path's end at rest, so
    that the reference the arm tracks stays consistent (the path is not defined beyond)."""
    out = xs.copy()
    beyond = (out[:, 0] < 0.0) | (out[:, 0] > 1.0)
    if beyond.any():
        out[beyond, 0] = np.clip(out[beyond, 0], 0.0, 1.0)
        out[beyond, 4] = 0.0
        out[beyond, 8] = 0.0
    return out
