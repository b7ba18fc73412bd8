"""Optimized excitation (eqs. 4-9): a joint Fourier series that minimizes the condition number
of the weighted information matrix (``conditioning``), within the joint, velocity, acceleration
and torque limits and with positive collision clearance (``constraints``).

SLSQP (scipy's active-set SQP, as the paper's active-set solver) runs on eq. (5) in bound form
(``_Epigraph``) from a seeded start, and the best feasible iterate is checked again on a fine
grid against the unshrunk limits.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import minimize
from tqdm import tqdm

from waiter_env.robot.model import RobotModel

from ..base_parameters import BaseParameters
from ..clearance import Clearance
from ..conditioning import ConditionObjective
from ..constraints import ExcitationConstraints, ExcitationLimits, check_excitation, coefficient_bounds
from ..errors import IdentificationError
from ..fourier import FourierTrajectory, period_grid
from .config import ExcitationConfig

__all__ = ["ConditionObjective", "ExcitationConfig", "ExcitationConstraints", "ExcitationLimits",
           "ExcitationResult", "check_excitation", "optimize_excitation", "seeded_start"]

N = 6


@dataclass
class ExcitationResult:
    """The seeded start and the optimized excitation, with their condition numbers (of the
    weighted information matrix) and the fine-grid checks. ``source`` says where it came from
    (``store``: "optimized" or "stored", with the stored file's name and key)."""

    start: FourierTrajectory
    optimized: FourierTrajectory
    cond_start: float
    cond_optimized: float
    check_start: dict
    check_optimized: dict
    solver: dict = field(default_factory=dict)
    source: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"start": self.start.to_json(), "optimized": self.optimized.to_json(),
                "cond_information_start": self.cond_start,
                "cond_information_optimized": self.cond_optimized,
                "cond_ratio": self.cond_start / self.cond_optimized,
                "check_start": self.check_start, "check_optimized": self.check_optimized,
                "solver": self.solver, "source": self.source}

    @classmethod
    def from_json(cls, doc: dict) -> "ExcitationResult":
        """The result ``to_json`` wrote, exactly (JSON keeps every float's bits).

        Raises:
            IdentificationError: a field is missing, of the wrong shape or not finite.
        """
        try:
            trajs = [_trajectory_from_json(doc[name]) for name in ("start", "optimized")]
            conds = [float(doc[f"cond_information_{name}"]) for name in ("start", "optimized")]
            checks = [dict(doc[f"check_{name}"]) for name in ("start", "optimized")]
            solver = dict(doc.get("solver", {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise IdentificationError(f"not an excitation result: {type(exc).__name__} {exc}") from None
        if not all(np.isfinite(c) and c >= 1.0 for c in conds):
            raise IdentificationError(f"not an excitation result: condition numbers {conds}")
        return cls(*trajs, *conds, *checks, solver=solver, source=dict(doc.get("source", {})))


def _trajectory_from_json(doc: dict) -> FourierTrajectory:
    w0 = float(doc["w0_rad_s"])
    coeffs = np.asarray(doc["coefficients"], float)
    if coeffs.ndim != 2 or coeffs.shape[0] != N or coeffs.shape[1] % 2 != 1 or not np.all(np.isfinite(coeffs)):
        raise ValueError(f"coefficients of shape {coeffs.shape} (want 6 x (1 + 2 N_F), finite)")
    if not (np.isfinite(w0) and w0 > 0):
        raise ValueError(f"w0_rad_s = {w0}")
    return FourierTrajectory(w0, coeffs)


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

    def log_eigenvalues(self, x) -> np.ndarray:
        """The values of ``ConditionObjective.log_eigenvalues`` without their gradients, bit for
        bit: SLSQP's line search reads only values, and the gradients cost about 7 times as much."""
        A = self.obj.matrix(x)
        lam = np.linalg.eigh(A.T @ A)[0]
        idx = list(range(self.n_low)) + list(range(len(lam) - self.n_high, len(lam)))
        return np.log(np.sqrt(np.maximum(lam[idx], 1e-300)) ** 2)

    def _eigen(self, z):
        v = self.log_eigenvalues(z[:self.n_x])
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
    best = {"x": x0, "f": objective.log_cond(x0)}
    problem = _Epigraph(objective, cons, x0.size, config.n_low_eigen, config.n_high_eigen)
    bounds = coefficient_bounds(limits, config) + [(None, None)] * 2
    bar = tqdm(total=config.max_iter, desc="excitation (SLSQP)", unit="it", disable=not progress)
    count = {"it": 0}

    def callback(zk, final: bool = False):
        xk = zk[:x0.size]
        f = objective.log_cond(xk)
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
