"""Settings of the excitation (eqs. 4-9) and of its optimization: its own module, so that
``constraints`` and ``excitation`` both import it and not each other."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import IdentificationError

N = 6


@dataclass(frozen=True)
class ExcitationConfig:
    """Settings of the excitation and its optimization.

    Attributes:
        n_harmonics: N_F of eq. (4).
        w0_rad_s: base frequency w0, rad/s; the period is 2 pi / w0.
        n_objective: grid times per period for the condition number.
        n_constraint: grid times per period for the limits (6)-(8) and the torque limit.
        n_clearance: grid times per period for the clearance (9) during the optimization.
        n_check: grid times per period of the final check.
        q_margin_rad: distance kept from the mechanical joint limits (6).
        qd_scale: fraction of Table 3's velocities allowed (7).
        qdd_max_rad_s2: acceleration limits (8): the paper gives none for the excitation; these
            keep the nominal torques well inside Table 3 at w0 = 0.8 rad/s.
        tau_scale: nominal torques stay within this fraction of Q_max (headroom for the PD).
        clearance_min_m: f(q) must exceed this on the optimization's grid (9); the fine check
            asks f(q) > 0 between the grid points too.
        grid_margin: the optimization's grids use this fraction of each bound, so that the
            fine check between the grid points passes too.
        start_fill: the seeded start uses this fraction of each joint's tightest linear limit.
        max_iter: SLSQP iterations in all.
        ftol: SLSQP's tolerance on log cond.
        max_restarts: SLSQP runs, each restarted from the best feasible iterate with a fresh
            Hessian (the smallest singular value is not smooth where two cross).
        restart_gain: restart only while a run lowered log cond by more than this.
        n_low_eigen, n_high_eigen: eigenvalues bounded separately in the epigraph form.
    """

    n_harmonics: int = 5
    w0_rad_s: float = 0.8
    n_objective: int = 250
    n_constraint: int = 200
    n_clearance: int = 100
    n_check: int = 4000
    q_margin_rad: float = 0.1
    qd_scale: float = 0.6
    qdd_max_rad_s2: tuple = (6.0, 6.0, 8.0, 12.0, 12.0, 15.0)
    tau_scale: float = 0.7
    clearance_min_m: float = 0.05
    grid_margin: float = 0.98
    start_fill: float = 0.8
    max_iter: int = 150
    ftol: float = 1e-6
    max_restarts: int = 2
    n_low_eigen: int = 6
    n_high_eigen: int = 2
    restart_gain: float = 0.1

    def check(self) -> None:
        if self.n_harmonics < 1:
            raise IdentificationError(f"n_harmonics must be >= 1, got {self.n_harmonics}")
        if not np.isfinite(self.w0_rad_s) or self.w0_rad_s <= 0:
            raise IdentificationError(f"w0 must be a positive frequency in rad/s, got {self.w0_rad_s}")
        min_grid = 4 * self.n_harmonics + 2
        for name in ("n_objective", "n_constraint", "n_clearance", "n_check"):
            if getattr(self, name) < min_grid:
                raise IdentificationError(f"{name} = {getattr(self, name)} grid points cannot resolve "
                                          f"{self.n_harmonics} harmonics (need >= {min_grid})")
        if len(self.qdd_max_rad_s2) != N or min(self.qdd_max_rad_s2) <= 0:
            raise IdentificationError(f"qdd_max_rad_s2 must be 6 positive numbers, got {self.qdd_max_rad_s2}")
        for name in ("qd_scale", "tau_scale", "grid_margin", "start_fill"):
            if not 0 < getattr(self, name) <= 1:
                raise IdentificationError(f"{name} must be in (0, 1], got {getattr(self, name)}")
