"""Joint Fourier series (eq. 4) with exact first and second time derivatives."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_JOINTS = 6


def fourier_basis(w0_rad_s: float, n_harmonics: int, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Basis rows of eq. (4) and their time derivatives, each (n, 1 + 2 N_F).

    Per joint the coefficient vector is (q0, a_1..a_NF, b_1..b_NF), and
    q(t) = q0 + sum_l a_l / (w0 l) sin(w0 l t) - b_l / (w0 l) cos(w0 l t), so that
    qd(t) = sum_l a_l cos(w0 l t) + b_l sin(w0 l t).
    """
    t = np.atleast_1d(np.asarray(t_s, float))[:, None]
    wl = w0_rad_s * np.arange(1, n_harmonics + 1)[None, :]
    s, c = np.sin(wl * t), np.cos(wl * t)
    ones, zeros = np.ones_like(t), np.zeros_like(t)
    b0 = np.hstack([ones, s / wl, -c / wl])
    b1 = np.hstack([zeros, c, s])
    b2 = np.hstack([zeros, -wl * s, wl * c])
    return b0, b1, b2


@dataclass(frozen=True)
class FourierTrajectory:
    """Six joint Fourier series (eq. 4).

    Attributes:
        w0_rad_s: base frequency w0, rad/s.
        coefficients: (6, 1 + 2 N_F) per joint (q0 rad, a_1..a_NF rad/s, b_1..b_NF rad/s).
    """

    w0_rad_s: float
    coefficients: np.ndarray

    @property
    def n_harmonics(self) -> int:
        return (self.coefficients.shape[1] - 1) // 2

    @property
    def period_s(self) -> float:
        return 2.0 * np.pi / self.w0_rad_s

    def evaluate(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q (rad), qd (rad/s), qdd (rad/s^2) at the times t_s (n,), each (n, 6)."""
        b0, b1, b2 = fourier_basis(self.w0_rad_s, self.n_harmonics, t_s)
        c = self.coefficients.T
        return b0 @ c, b1 @ c, b2 @ c

    def with_flat(self, x: np.ndarray) -> "FourierTrajectory":
        return FourierTrajectory(self.w0_rad_s, np.asarray(x, float).reshape(self.coefficients.shape))

    def to_json(self) -> dict:
        return {"w0_rad_s": self.w0_rad_s, "n_harmonics": self.n_harmonics, "period_s": self.period_s,
                "coefficients": self.coefficients.tolist(),
                "layout": "per joint: q0, a_1..a_NF, b_1..b_NF (eq. 4)"}


def period_grid(w0_rad_s: float, n: int) -> np.ndarray:
    """n equally spaced times over one period, s, offset by half a step: t = 0 is a rest point
    where sign(qd) (the Coulomb columns) would flip under any perturbation."""
    return (np.arange(n) + 0.5) * (2.0 * np.pi / w0_rad_s) / n


def rest_constraint_matrix(w0_rad_s: float, n_harmonics: int) -> np.ndarray:
    """(2, 1 + 2 N_F) rows C with C @ c_i = (qd_i(0), qdd_i(0)): the series starts and, after
    whole periods, ends at rest when both vanish."""
    b0, b1, b2 = fourier_basis(w0_rad_s, n_harmonics, [0.0])
    return np.vstack([b1, b2])
