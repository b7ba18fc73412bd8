"""Constraints of the excitation: joint range, velocity and acceleration limits (6)-(8), linear
in the Fourier coefficients and imposed on a grid; the nominal torque limit (headroom for the PD
on the plant) and the collision clearance (9), nonlinear; and the fine-grid check of a result."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from waiter_env.robot.model import RobotModel
from waiter_env.scenario import Scenario

from .clearance import Clearance
from .excitation.config import ExcitationConfig
from .fourier import FourierTrajectory, fourier_basis, period_grid, rest_constraint_matrix
from .sensitivity import RegressorJacobians

N = 6


@dataclass(frozen=True)
class ExcitationLimits:
    """Bounds of eqs. (6)-(9), each (6,) except the clearance."""

    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    qd_max_rad_s: np.ndarray
    qdd_max_rad_s2: np.ndarray
    tau_max_nm: np.ndarray
    clearance_min_m: float

    @classmethod
    def from_scenario(cls, scenario: Scenario, model: RobotModel, config: ExcitationConfig) -> "ExcitationLimits":
        return cls(q_min_rad=model.q_min_rad + config.q_margin_rad,
                   q_max_rad=model.q_max_rad - config.q_margin_rad,
                   qd_max_rad_s=config.qd_scale * np.asarray(scenario.limits.qd_max_rad_s, float),
                   qdd_max_rad_s2=np.asarray(config.qdd_max_rad_s2, float),
                   tau_max_nm=config.tau_scale * np.asarray(scenario.limits.tau_max_nm, float),
                   clearance_min_m=config.clearance_min_m)

    def to_json(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}


class ExcitationConstraints:
    """Constraints of SLSQP as values >= 0: linear limits (6)-(8), rest-to-rest equalities,
    nominal torque within tau_max, clearance (9). Bounds are shrunk by ``margin``."""

    def __init__(self, model: RobotModel, clearance: Clearance, limits: ExcitationLimits,
                 config: ExcitationConfig, margin: float):
        self.model, self.clearance, self.limits = model, clearance, limits
        self.shape = (N, 1 + 2 * config.n_harmonics)
        self.b_lin = fourier_basis(config.w0_rad_s, config.n_harmonics,
                                   period_grid(config.w0_rad_s, config.n_constraint))
        self.b_col = fourier_basis(config.w0_rad_s, config.n_harmonics,
                                   period_grid(config.w0_rad_s, config.n_clearance))[0]
        self.G, self.h = self._linear(margin)
        self.E = np.kron(np.eye(N), rest_constraint_matrix(config.w0_rad_s, config.n_harmonics))
        self.tau_lim = margin * limits.tau_max_nm
        self.jac = RegressorJacobians(model)
        self.pi = model.standard_parameters()
        self._cache: dict = {}

    def _linear(self, margin: float):
        """G x <= h over the grid, rows scaled to O(1): q in range, |qd| and |qdd| bounded."""
        lim = self.limits
        mid, half = (lim.q_max_rad + lim.q_min_rad) / 2, (lim.q_max_rad - lim.q_min_rad) / 2
        rows, rhs = [], []
        for j in range(N):
            sel = np.zeros((1, N))
            sel[0, j] = 1.0
            for b, bound in ((self.b_lin[1], lim.qd_max_rad_s[j]), (self.b_lin[2], lim.qdd_max_rad_s2[j])):
                rows += [np.kron(sel, b) / bound, -np.kron(sel, b) / bound]
                rhs += [np.full(len(b), margin)] * 2
            b0 = self.b_lin[0]
            rows += [np.kron(sel, b0) / half[j], -np.kron(sel, b0) / half[j]]
            rhs += [np.full(len(b0), (mid[j] + margin * half[j]) / half[j]),
                    np.full(len(b0), (-mid[j] + margin * half[j]) / half[j])]
        return np.vstack(rows), np.concatenate(rhs)

    def _states(self, x, basis):
        c = np.asarray(x, float).reshape(self.shape).T
        return tuple(b @ c for b in basis)

    def _torque(self, x):
        key = ("tau", np.asarray(x).tobytes())
        if key not in self._cache:
            q, qd, qdd = self._states(x, self.b_lin)
            tau = self.model.inverse_dynamics(q, qd, qdd)
            d = self.jac.jacobians(self.pi, q, qd, qdd)
            J = np.einsum("rkij,rkc->kijc", d, np.stack(self.b_lin)).reshape(tau.size, -1)
            self._cache = {k: v for k, v in self._cache.items() if k[0] != "tau"}
            self._cache[key] = (tau.ravel() / np.tile(self.tau_lim, len(q)), J / np.tile(self.tau_lim, len(q))[:, None])
        return self._cache[key]

    def _clear(self, x, with_grad: bool):
        key = ("col", np.asarray(x).tobytes())
        hit = self._cache.get(key)
        if hit is None or (with_grad and hit[1] is None):
            q = self._states(x, (self.b_col,))[0]
            f = self.clearance.distances(q)
            J = None
            if with_grad:
                gq = np.array([self.clearance.gradient(qk, fk) for qk, fk in zip(q, f)])
                J = (gq[:, :, None] * self.b_col[:, None, :]).reshape(len(q), -1)
            self._cache = {k: v for k, v in self._cache.items() if k[0] != "col"}
            self._cache[key] = hit = (f, J)
        return hit

    def inequality(self, x) -> np.ndarray:
        tau, _ = self._torque(x)
        f, _ = self._clear(x, False)
        return np.concatenate([self.h - self.G @ x, 1.0 - tau, 1.0 + tau,
                               (f - self.limits.clearance_min_m) / 0.1])

    def inequality_jac(self, x) -> np.ndarray:
        _, J_tau = self._torque(x)
        _, J_col = self._clear(x, True)
        return np.vstack([-self.G, -J_tau, J_tau, J_col / 0.1])

    def equality(self, x) -> np.ndarray:
        return self.E @ x


def coefficient_bounds(limits: ExcitationLimits, config: ExcitationConfig) -> list[tuple[float, float]]:
    """Box bounds that keep SLSQP's steps sane: q0 within the joint range, and each a_l, b_l
    within the velocity limit (|qd| <= qd_max needs no single coefficient beyond it)."""
    nf = config.n_harmonics
    out = []
    for j in range(N):
        out.append((float(limits.q_min_rad[j]), float(limits.q_max_rad[j])))
        out += [(-float(limits.qd_max_rad_s[j]), float(limits.qd_max_rad_s[j]))] * (2 * nf)
    return out


def check_excitation(traj: FourierTrajectory, model: RobotModel, clearance: Clearance,
                     limits: ExcitationLimits, n_grid: int) -> dict:
    """Each limit's worst value on a fine grid over one period, as a fraction of its bound
    (<= 1 keeps it), the smallest clearance, and ``feasible``: every fraction <= 1 and
    f(q) > 0 (eq. 9; the optimization keeps clearance_min_m on its coarser grid)."""
    t = period_grid(traj.w0_rad_s, n_grid)
    q, qd, qdd = traj.evaluate(t)
    tau = model.inverse_dynamics(q, qd, qdd)
    mid, half = (limits.q_max_rad + limits.q_min_rad) / 2, (limits.q_max_rad - limits.q_min_rad) / 2
    stride = max(1, n_grid // 1000)
    f = clearance.distances(q[::stride])
    out = {"q_range_frac": (np.abs(q - mid) / half).max(axis=0).tolist(),
           "qd_frac": (np.abs(qd) / limits.qd_max_rad_s).max(axis=0).tolist(),
           "qdd_frac": (np.abs(qdd) / limits.qdd_max_rad_s2).max(axis=0).tolist(),
           "tau_frac": (np.abs(tau) / limits.tau_max_nm).max(axis=0).tolist(),
           "min_clearance_m": float(f.min()), "clearance_grid_points": len(f),
           "rest_at_start": bool(np.abs(np.concatenate(traj.evaluate([0.0])[1:])).max() < 1e-9)}
    worst = max(max(out[k]) for k in ("q_range_frac", "qd_frac", "qdd_frac", "tau_frac"))
    out["worst_frac"] = float(worst)
    out["feasible"] = bool(worst <= 1.0 and out["min_clearance_m"] > 0.0 and out["rest_at_start"])
    return out
