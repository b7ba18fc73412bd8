"""Weighted least squares (eqs. 2, 3, 10): p_B minimizing |W (Theta_B p_B - Q_M)|.

Solved by ``numpy.linalg.lstsq`` on the weighted stacked system (an orthogonal factorization,
never the explicit inverse of eq. 10). Data that cannot give a trustworthy fit is refused with a
one-line IdentificationError: non-finite samples, too few samples, or a regressor that is rank
deficient (or nearly: its column-equilibrated condition number exceeds ``max_cond``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .errors import IdentificationError
from .measurement import check_finite
from .regressor import weighted_rows, weights

MIN_ROWS_PER_PARAMETER = 10
MAX_COND = 1e8


@dataclass
class Estimate:
    """Result of the weighted least squares.

    Attributes:
        p_base: (n_base,) estimated base parameters.
        std: (n_base,) their standard deviations from the weighted residual.
        cond_weighted: condition number of W Theta_B (its square is the information matrix's).
        cond_equilibrated: the same after scaling every column to unit norm (the rank test).
        n_samples: samples offered (6 equations each).
        n_equations: equations used.
        residual_rms: RMS of the weighted residual e (eq. 2), a fraction of Q_max.
    """

    p_base: np.ndarray
    std: np.ndarray
    cond_weighted: float
    cond_equilibrated: float
    n_samples: int
    residual_rms: float
    n_equations: int = 0

    def to_json(self) -> dict:
        return {"n_samples": self.n_samples, "n_equations": self.n_equations,
                "cond_weighted_regressor": self.cond_weighted,
                "cond_information": self.cond_weighted ** 2,
                "cond_equilibrated": self.cond_equilibrated, "residual_rms_frac": self.residual_rms,
                "std": self.std.tolist()}


def weighted_least_squares(Y_base: np.ndarray, tau_nm: np.ndarray, tau_max_nm,
                           names: list[str] | None = None, max_cond: float = MAX_COND,
                           keep: np.ndarray | None = None) -> Estimate:
    """Estimate the base parameters from regressor rows and measured torques.

    Args:
        Y_base: (n, 6, n_base) base regressor Theta_B at n samples.
        tau_nm: (n, 6) measured motor torques Q_M.
        tau_max_nm: (6,) Q_max for W = diag(1 / Q_max) (eq. 3).
        names: base-parameter names for the error messages.
        max_cond: largest accepted condition number of the column-equilibrated W Theta_B.
        keep: (n, 6) bool, the equations to use (default all).
    """
    Y_base, tau_nm = np.asarray(Y_base, float), np.asarray(tau_nm, float)
    n, n_base = Y_base.shape[0], Y_base.shape[-1]
    names = names or [f"p_B[{i}]" for i in range(n_base)]
    if tau_nm.shape != (n, 6):
        raise IdentificationError(f"torques have shape {tau_nm.shape}, the regressor {n} samples of 6 joints")
    check_finite("regressor", Y_base)
    check_finite("measured torque", tau_nm)
    rows = np.ones(6 * n, bool) if keep is None else np.asarray(keep, bool).reshape(-1)
    if rows.size != 6 * n:
        raise IdentificationError(f"keep has {rows.size} entries, the data {6 * n} equations")
    if rows.sum() < MIN_ROWS_PER_PARAMETER * n_base:
        raise IdentificationError(f"the data is too short: {n} samples give {int(rows.sum())} equations "
                                  f"for {n_base} base parameters (need >= {MIN_ROWS_PER_PARAMETER * n_base})")
    w = weights(tau_max_nm)
    A, b = weighted_rows(Y_base, w)[rows], (tau_nm * w).ravel()[rows]
    cond_eq = _check_rank(A, names, max_cond)
    p, *_ = np.linalg.lstsq(A, b, rcond=None)
    r = A @ p - b
    R = np.linalg.qr(A, mode="r")
    sv = np.linalg.svd(R, compute_uv=False)
    dof = max(A.shape[0] - n_base, 1)
    R_inv = sla.solve_triangular(R, np.eye(n_base))  # for the covariance only, not the fit
    std = np.sqrt(r @ r / dof) * np.linalg.norm(R_inv, axis=1)
    return Estimate(p_base=p, std=std, cond_weighted=float(sv[0] / sv[-1]), cond_equilibrated=cond_eq,
                    n_samples=n, residual_rms=float(np.sqrt(np.mean(r**2))), n_equations=int(rows.sum()))


def _check_rank(A: np.ndarray, names: list[str], max_cond: float) -> float:
    """Condition number of A with unit-norm columns; raise if a column is zero or the matrix is
    (nearly) rank deficient, naming the parameter that dominates the least excited direction."""
    norms = np.linalg.norm(A, axis=0)
    dead = np.flatnonzero(norms <= 1e-12 * max(norms.max(), 1e-300))
    if dead.size:
        raise IdentificationError(f"rank-deficient data: the regressor column of {names[dead[0]]} is zero "
                                  f"({dead.size} such columns): the motion does not excite it")
    R = np.linalg.qr(A / norms, mode="r")
    _, s, Vt = np.linalg.svd(R)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
    if not cond <= max_cond:
        j = int(np.argmax(np.abs(Vt[-1])))
        raise IdentificationError(f"rank-deficient data: condition number {cond:.3g} > {max_cond:.3g}; "
                                  f"the least excited direction is mostly {names[j]}")
    return cond
