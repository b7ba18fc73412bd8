"""Optimized excitation (eqs. 4-9): a joint Fourier series that minimizes the condition number
of the weighted information matrix, within the joint, velocity, acceleration and torque limits
and with positive collision clearance.

SLSQP (scipy's active-set SQP, as the paper's active-set solver) runs on
log cond(Theta_B^T W^T W Theta_B) (eq. 5). Its gradient is analytic: d sigma = u^T dA v for the
extreme singular triplets of A = W Theta_B, with dA from pinocchio's RNEA derivatives. The limits
(6)-(8) are linear in the Fourier coefficients and are imposed on a grid; the torque limit (kept
below a fraction of Q_max so that the PD has headroom on the plant) and the clearance (9) are
nonlinear. The result is checked again on a fine grid against the unshrunk limits.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import minimize
from tqdm import tqdm

from waiter_env.model import RobotModel
from waiter_env.scenario import Scenario

from .base_parameters import BaseParameters
from .clearance import Clearance
from .errors import IdentificationError
from .fourier import FourierTrajectory, fourier_basis, rest_constraint_matrix
from .regressor import stacked_regressor, weighted_rows, weights
from .sensitivity import RegressorJacobians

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


@dataclass
class ExcitationResult:
    """The seeded start and the optimized excitation, with their condition numbers (of the
    weighted information matrix) and the fine-grid checks."""

    start: FourierTrajectory
    optimized: FourierTrajectory
    cond_start: float
    cond_optimized: float
    check_start: dict
    check_optimized: dict
    solver: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"start": self.start.to_json(), "optimized": self.optimized.to_json(),
                "cond_information_start": self.cond_start,
                "cond_information_optimized": self.cond_optimized,
                "cond_ratio": self.cond_start / self.cond_optimized,
                "check_start": self.check_start, "check_optimized": self.check_optimized,
                "solver": self.solver}


def period_grid(w0_rad_s: float, n: int) -> np.ndarray:
    """n equally spaced times over one period, s, offset by half a step: t = 0 is a rest point
    where sign(qd) (the Coulomb columns) would flip under any perturbation."""
    return (np.arange(n) + 0.5) * (2.0 * np.pi / w0_rad_s) / n


class ConditionObjective:
    """log cond of the weighted information matrix (eq. 5) on a grid over one period, and its
    analytic gradient."""

    def __init__(self, model: RobotModel, base: BaseParameters, tau_max_nm, w0_rad_s: float,
                 n_harmonics: int, n_grid: int):
        self.model, self.base = model, base
        self.w = weights(tau_max_nm)
        self.shape = (N, 1 + 2 * n_harmonics)
        self.b = fourier_basis(w0_rad_s, n_harmonics, period_grid(w0_rad_s, n_grid))
        self.jac = RegressorJacobians(model)

    def _states(self, x):
        c = np.asarray(x, float).reshape(self.shape).T
        return tuple(b @ c for b in self.b)

    def matrix(self, x) -> np.ndarray:
        """W Theta_B stacked over the grid, (6 n, n_base)."""
        return weighted_rows(self.base.columns(stacked_regressor(self.model, *self._states(x))), self.w)

    def _eig(self, x):
        """Eigen-decomposition of the information matrix A^T A (ascending); a 48 x 48 eigh is
        far cheaper than an SVD of the tall A and accurate enough at the conditions met here."""
        A = self.matrix(x)
        lam, V = np.linalg.eigh(A.T @ A)
        return A, lam, V

    def information_cond(self, x) -> float:
        """cond(Theta_B^T W^T W Theta_B) (eq. 5)."""
        _, lam, _ = self._eig(x)
        return float(lam[-1] / lam[0]) if lam[0] > 0 else np.inf

    def value_and_grad(self, x) -> tuple[float, np.ndarray]:
        """log cond of the information matrix and its gradient: d lambda = 2 sigma u^T dA v."""
        states = self._states(x)
        A, lam, V = self._eig(x)
        if lam[0] <= 0:
            return np.inf, np.zeros(np.size(x))
        off = self.jac.offset_terms(*states)
        grad = 0.0
        for k, sign in ((-1, 1.0), (0, -1.0)):
            v = V[:, k]
            sigma = np.sqrt(lam[k])
            grad = grad + sign * 2.0 * self._sigma_grad(A @ v / sigma, v, states, off) / sigma
        return float(np.log(lam[-1] / lam[0])), grad

    def log_eigenvalues(self, x, n_low: int, n_high: int) -> tuple[np.ndarray, np.ndarray]:
        """log of the n_low smallest and the n_high largest eigenvalues of the information
        matrix, (n_low + n_high,), and their gradients (n_low + n_high, n_x), cached for x."""
        key = np.asarray(x, float).tobytes()
        if getattr(self, "_last", (None,))[0] != key:
            states = self._states(x)
            A, lam, V = self._eig(x)
            off = self.jac.offset_terms(*states)
            idx = list(range(n_low)) + list(range(len(lam) - n_high, len(lam)))
            sig = np.sqrt(np.maximum(lam[idx], 1e-300))
            grads = [2.0 * self._sigma_grad(A @ V[:, k] / sk, V[:, k], states, off) / sk
                     for k, sk in zip(idx, sig)]
            self._last = (key, np.log(sig**2), np.array(grads))
        return self._last[1], self._last[2]

    def _sigma_grad(self, u, v, states, off) -> np.ndarray:
        """d sigma / dx = u^T (dA/dx) v, (n_x,)."""
        pi_v = np.zeros(72)
        pi_v[self.base.independent] = v
        d = self.jac.jacobians(pi_v, *states, offset_terms=off)
        uw = u.reshape(-1, N) * self.w
        g = np.einsum("ki,rkij->rkj", uw, d)
        return sum(b.T @ gr for b, gr in zip(self.b, g)).T.ravel()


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
            tau = np.array([self.model.inverse_dynamics(*z) for z in zip(q, qd, qdd)])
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

    def for_slsqp(self) -> list[dict]:
        return [{"type": "ineq", "fun": self.inequality, "jac": self.inequality_jac},
                {"type": "eq", "fun": self.equality, "jac": lambda x: self.E}]


def check_excitation(traj: FourierTrajectory, model: RobotModel, clearance: Clearance,
                     limits: ExcitationLimits, n_grid: int) -> dict:
    """Each limit's worst value on a fine grid over one period, as a fraction of its bound
    (<= 1 keeps it), the smallest clearance, and ``feasible``: every fraction <= 1 and
    f(q) > 0 (eq. 9; the optimization keeps clearance_min_m on its coarser grid)."""
    t = period_grid(traj.w0_rad_s, n_grid)
    q, qd, qdd = traj.evaluate(t)
    tau = np.array([model.inverse_dynamics(*z) for z in zip(q, qd, qdd)])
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


def seeded_start(model: RobotModel, clearance: Clearance, limits: ExcitationLimits,
                 config: ExcitationConfig, seed: int) -> FourierTrajectory:
    """Random Fourier coefficients (seeded) around mid-range, at rest at t = 0, each joint scaled
    to ``start_fill`` of its tightest linear limit, then shrunk until torques and clearance hold."""
    rng = np.random.default_rng(seed)
    nf = config.n_harmonics
    l = np.arange(1, nf + 1)
    a = rng.standard_normal((N, nf))
    b = rng.standard_normal((N, nf))
    a -= a.mean(axis=1, keepdims=True)                      # qd(0) = sum a = 0
    b -= np.outer(b @ l, l) / (l @ l)                        # qdd(0) = w0 sum l b = 0
    shape = FourierTrajectory(config.w0_rad_s, np.hstack([np.zeros((N, 1)), a, b]))
    q, qd, qdd = shape.evaluate(period_grid(config.w0_rad_s, config.n_check))
    mid, half = (limits.q_max_rad + limits.q_min_rad) / 2, (limits.q_max_rad - limits.q_min_rad) / 2
    scale = np.min([half / np.abs(q).max(axis=0), limits.qd_max_rad_s / np.abs(qd).max(axis=0),
                    limits.qdd_max_rad_s2 / np.abs(qdd).max(axis=0)], axis=0) * config.start_fill
    coeffs = shape.coefficients * scale[:, None]
    coeffs[:, 0] = mid
    for _ in range(40):
        traj = FourierTrajectory(config.w0_rad_s, coeffs.copy())
        if check_excitation(traj, model, clearance, limits, max(config.n_constraint, 400))["feasible"]:
            return traj
        coeffs[:, 1:] *= 0.85
    raise IdentificationError(f"no feasible start for seed {seed}: the mid-range pose "
                              f"{np.round(mid, 3).tolist()} rad violates a limit or the clearance")


class _Epigraph:
    """eq. (5) in bound form for SLSQP: z = (x, t, s), minimize t - s subject to
    log lambda_i(x) >= s for the n_low smallest and log lambda_j(x) <= t for the n_high largest
    eigenvalues, plus the excitation constraints. Near the optimum several small eigenvalues
    coalesce and log cond is not smooth there; each eigenvalue as a constraint of its own gives
    the SQP a smooth local model (the usual treatment of eigenvalue optimization)."""

    def __init__(self, objective: ConditionObjective, cons: "ExcitationConstraints", n_x: int,
                 n_low: int, n_high: int):
        self.obj, self.cons, self.n_x, self.n_low, self.n_high = objective, cons, n_x, n_low, n_high

    def start(self, x: np.ndarray) -> np.ndarray:
        v, _ = self.obj.log_eigenvalues(x, self.n_low, self.n_high)
        return np.concatenate([x, [v[self.n_low:].max(), v[:self.n_low].min()]])

    def objective(self, z):
        g = np.zeros(len(z))
        g[self.n_x], g[self.n_x + 1] = 1.0, -1.0
        return float(z[self.n_x] - z[self.n_x + 1]), g

    def _eigen(self, z):
        v, _ = self.obj.log_eigenvalues(z[:self.n_x], self.n_low, self.n_high)
        return np.concatenate([v[:self.n_low] - z[self.n_x + 1], z[self.n_x] - v[self.n_low:]])

    def _eigen_jac(self, z):
        _, g = self.obj.log_eigenvalues(z[:self.n_x], self.n_low, self.n_high)
        J = np.zeros((len(g), len(z)))
        J[:self.n_low, :self.n_x], J[:self.n_low, self.n_x + 1] = g[:self.n_low], -1.0
        J[self.n_low:, :self.n_x], J[self.n_low:, self.n_x] = -g[self.n_low:], 1.0
        return J

    def constraints(self) -> list[dict]:
        pad = lambda J: np.hstack([J, np.zeros((J.shape[0], 2))])  # noqa: E731
        n = self.n_x
        return [{"type": "ineq", "fun": self._eigen, "jac": self._eigen_jac},
                {"type": "ineq", "fun": lambda z: self.cons.inequality(z[:n]),
                 "jac": lambda z: pad(self.cons.inequality_jac(z[:n]))},
                {"type": "eq", "fun": lambda z: self.cons.equality(z[:n]), "jac": lambda z: pad(self.cons.E)}]


def coefficient_bounds(limits: ExcitationLimits, config: ExcitationConfig) -> list[tuple[float, float]]:
    """Box bounds that keep SLSQP's steps sane: q0 within the joint range, and each a_l, b_l
    within the velocity limit (|qd| <= qd_max needs no single coefficient beyond it)."""
    nf = config.n_harmonics
    out = []
    for j in range(N):
        out.append((float(limits.q_min_rad[j]), float(limits.q_max_rad[j])))
        out += [(-float(limits.qd_max_rad_s[j]), float(limits.qd_max_rad_s[j]))] * (2 * nf)
    return out


def optimize_excitation(model: RobotModel, base: BaseParameters, clearance: Clearance,
                        limits: ExcitationLimits, tau_weight_nm, config: ExcitationConfig,
                        seed: int, progress: bool = True) -> ExcitationResult:
    """Minimize cond of the weighted information matrix (eq. 5) s.t. (6)-(9), by SLSQP from the
    seeded start. Returns the best iterate that keeps every constraint on the optimization grid,
    checked again on the fine grid."""
    config.check()
    start = seeded_start(model, clearance, limits, config, seed)
    objective = ConditionObjective(model, base, tau_weight_nm, config.w0_rad_s, config.n_harmonics,
                                   config.n_objective)
    cons = ExcitationConstraints(model, clearance, limits, config, config.grid_margin)
    x0 = start.coefficients.ravel()
    best = {"x": x0, "f": objective.value_and_grad(x0)[0]}
    problem = _Epigraph(objective, cons, x0.size, config.n_low_eigen, config.n_high_eigen)
    bounds = coefficient_bounds(limits, config) + [(None, None)] * 2
    bar = tqdm(total=config.max_iter, desc="excitation (SLSQP)", unit="it", disable=not progress)
    count = {"it": 0}

    def callback(zk, final: bool = False):
        xk = zk[:x0.size]
        f = objective.value_and_grad(xk)[0]
        feasible = cons.inequality(xk).min() >= -1e-9 and np.abs(cons.equality(xk)).max() < 1e-9
        if feasible and f < best["f"]:
            best.update(x=xk.copy(), f=f)
        if not final:
            count["it"] += 1
            bar.update(1)
        bar.set_postfix(cond=f"{np.exp(f):.3g}", best=f"{np.exp(best['f']):.3g}")

    runs = []
    try:
        while len(runs) < config.max_restarts and count["it"] < config.max_iter:
            f_before = best["f"]
            res = minimize(problem.objective, problem.start(best["x"]), jac=True, method="SLSQP",
                           bounds=bounds, constraints=problem.constraints(), callback=callback,
                           options={"maxiter": config.max_iter - count["it"], "ftol": config.ftol})
            if np.all(np.isfinite(res.x)):
                callback(res.x, final=True)
            runs.append({"status": int(res.status), "message": str(res.message), "iterations": int(res.nit),
                         "evaluations": int(res.nfev), "cond_information": float(np.exp(best["f"]))})
            if f_before - best["f"] < config.restart_gain:
                break
    finally:
        bar.close()
    optimized = start.with_flat(best["x"])
    check_opt = check_excitation(optimized, model, clearance, limits, config.n_check)
    if not check_opt["feasible"]:
        raise IdentificationError(f"the optimized excitation breaks a limit on the fine grid "
                                  f"(worst {check_opt['worst_frac']:.3f} of its bound, clearance "
                                  f"{check_opt['min_clearance_m']:.3f} m); use denser grids or a smaller grid_margin")
    return ExcitationResult(
        start=start, optimized=optimized,
        cond_start=objective.information_cond(x0), cond_optimized=objective.information_cond(best["x"]),
        check_start=check_excitation(start, model, clearance, limits, config.n_check),
        check_optimized=check_opt,
        solver={"method": "SLSQP", "runs": runs, "iterations": int(sum(r["iterations"] for r in runs)),
                "seed": seed,
                "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}})
