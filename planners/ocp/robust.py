"""The robust plan: the time-optimal motion whose constraints hold in every world of ``[uncertainty]``.

A cup sticks while its specific force f (eq. 19) lies in the cone |f_t| <= mu f_z (eq. 18). On the
rigid tray, f at a point p of E is affine in p (a_E + alpha x p + omega x (omega x p) - g), and the
cone's violation |f_t| - mu f_z is convex in f, so it is convex in p: over each cup's position box
and its range of centre-of-mass heights it is largest at a corner. The robust OCP therefore puts a
cone at each cup's 4 box corners times the 2 ends of its height range (k = 8 per cup; fewer where a
range is left out), with the lowest mu. With ``OcpOptions.tip`` each cone's coefficient is
min(mu_low, r / h) for that corner's height h (tipping is checked at both height ends: r / h is not
affine in h, so this is exact for slip and sampled for tip). The torque constraint (eq. 29) carries
the heaviest cups. The cups' mass does not enter the cones (eq. 19 is per unit mass).

The plan's ``tau_ff`` is the nominal cups' (the cell's best guess), and ``plan.json`` gets a
``robust`` block: the nominal plan's t_e beside the robust one, and each range's share of the
difference to first order (``range_costs``), the largest of which ``binds``. This module holds
the parts; ``planners.ocp.plan_robust`` solves the nominal OCP, then the robust one from its optimum.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from waiter_env.robot.model import N_JOINTS, N_LINK_PARAMS, RobotModel
from waiter_env.scenario import Scenario
from waiter_env.uncertainty import box_corners

from ..errors import PlanningError
from ..toppra_baseline import BaselineError, plan_level_tray
from .feasibility import holding_violation

RANGES = ("mu", "cup_position_m", "com_height_factor", "cup_mass_factor")


@dataclass(frozen=True)
class ConeSet:
    """The points in E where the OCP keeps a friction cone, one row each (k,).

    Attributes:
        points_m: (k, 3) the points in E, m (a cup's centre of mass in one world).
        mu: (k,) the friction coefficient there; NaN: the solve's own mu (the nominal plan).
        tip_ratio: (k,) r / h_com there (the tip-over cone).
        cups: (k,) which cup (0-based) each point belongs to.
        worlds: (k,) each point's world, for messages and plan.json.
    """

    points_m: np.ndarray
    mu: np.ndarray
    tip_ratio: np.ndarray
    cups: np.ndarray
    worlds: tuple

    def coefficients(self, mu: float, tip: bool = True) -> np.ndarray:
        """(k,) each cone's coefficient before the margin: min(mu, r / h_com), or mu alone."""
        mu_k = np.where(np.isnan(self.mu), mu, self.mu)
        return np.minimum(mu_k, self.tip_ratio) if tip else mu_k

    def label(self, i: int) -> str:
        return self.worlds[i]

    def __len__(self) -> int:
        return len(self.points_m)


def nominal_cones(scenario: Scenario) -> ConeSet:
    """One cone per cup at its nominal point, with the solve's mu."""
    cups = scenario.cups
    n = cups.count
    return ConeSet(np.array(cups.positions_m, float), np.full(n, np.nan), np.full(n, cups.tip_ratio),
                   np.arange(n), tuple(f"cup {i + 1}" for i in range(n)))


def robust_cones(scenario: Scenario, only: str | None = None) -> ConeSet:
    """The cones of every corner world (module docstring); ``only``: that range alone, the others
    nominal, in the same number of rows (repeated points), so that it fits the same compiled OCP."""
    cups, u = scenario.cups, scenario.uncertainty
    take = lambda key: only is None or only == key
    mu = u.mu_range(cups.mu)[0] if take("mu") else cups.mu
    corners = box_corners(u.position_box_m)
    factors = np.unique(u.com_factor_range())
    points, mus, tips, owners, worlds = [], [], [], [], []
    for i, p in enumerate(np.asarray(cups.positions_m, float)):
        for dx, dy in corners:
            for f in factors:
                shift = (dx, dy) if take("cup_position_m") else (0.0, 0.0)
                fill = f if take("com_height_factor") else 1.0
                h = cups.com_height * fill
                points.append([p[0] + shift[0], p[1] + shift[1], p[2] - cups.com_height + h])
                mus.append(mu)
                tips.append(cups.radius_m / h)
                owners.append(i)
                worlds.append(f"cup {i + 1} with mu {mu:g}, moved ({1e3 * shift[0]:+.1f}, {1e3 * shift[1]:+.1f}) mm, "
                              f"its centre of mass x{fill:g} as high")
    return ConeSet(np.array(points), np.array(mus), np.array(tips), np.array(owners), tuple(worlds))


def heaviest_cups(scenario: Scenario) -> Scenario:
    """The scenario with its cups at the high end of ``uncertainty.cup_mass_factor``."""
    high = scenario.uncertainty.mass_factor_range()[1]
    return scenario if high == 1.0 else scenario.replace(cups__mass_kg=scenario.cups.mass_kg * high)


def worst_case(scenario: Scenario) -> Scenario:
    """The heaviest cups at the lowest mu: the world TOPP-RA's level-tray guess is planned for."""
    heavy = heaviest_cups(scenario)
    low = scenario.uncertainty.mu_range(scenario.cups.mu)[0]
    return heavy if low == heavy.cups.mu else heavy.replace(cups__mu=low)


def worst_case_baseline(scenario: Scenario, worst: Scenario, heavy_model: RobotModel, t_e_max_s: float):
    """TOPP-RA's level-tray motion in the worst case (the OCP's first guess), or a one-line refusal
    naming the range that leaves no motion at all."""
    try:
        baseline = plan_level_tray(worst, heavy_model)
    except BaselineError:
        violation = holding_violation(worst, heavy_model)
        if violation is None:
            return None
        raise PlanningError(f"{violation.message()}, with the heaviest cups of "
                            f"{scenario.uncertainty.describe('cup_mass_factor', scenario.cups.mu)}") from None
    if baseline.t_e > t_e_max_s:
        raise PlanningError(f"{scenario.uncertainty.describe('mu', scenario.cups.mu)}: TOPP-RA's level tray, the "
                            f"OCP's first guess, needs t_e = {baseline.t_e:.1f} s at the lowest mu, above the OCP's "
                            f"bound of {t_e_max_s:g} s")
    return baseline


def start_binding(exc, scenario: Scenario, cones: ConeSet) -> str:
    """The range that makes the start pose infeasible, as the scenario writes it."""
    u, mu = scenario.uncertainty, scenario.cups.mu
    if "torque" in str(exc):
        return f"the heaviest cups of {u.describe('cup_mass_factor', mu)}"
    tips = cones.tip_ratio.min() < np.nanmin(cones.mu)
    return u.describe("com_height_factor" if tips else "mu", mu)


def range_costs(ocp, scenario: Scenario) -> dict:
    """Each range's share of the robust plan's cost, to first order: dL/dp (IPOPT's multipliers
    times the node constraints' derivative in the parameters, ``WaiterOcp.parameter_sensitivity``)
    times the change of the parameters that the range makes, against the same rows with that range
    alone set back to its nominal value. A range left out costs 0."""
    u, cups = scenario.uncertainty, scenario.cups
    cones, tip, m = ocp.cones, ocp.options.tip, ocp.margin
    grad = ocp.parameter_sensitivity()
    nominal_h = cups.com_height
    h = cups.radius_m / cones.tip_ratio
    nominal_points = np.asarray(cups.positions_m, float)[cones.cups]
    mu_low = u.mu_range(cups.mu)[0]
    cone = lambda mu, ratio: (np.minimum(mu, ratio) if tip else np.broadcast_to(mu, ratio.shape)) * m * \
        ocp.tighten["non_slip"]
    robust_p = ocp.parameters(cone(mu_low, cones.tip_ratio))

    def without(key: str) -> np.ndarray:
        points = np.array(cones.points_m, float)
        mu, ratio = mu_low, cones.tip_ratio
        if key == "mu":
            mu = cups.mu
        if key == "com_height_factor":
            ratio = np.full(len(cones), cups.radius_m / nominal_h)
            points[:, 2] -= h - nominal_h
        if key == "cup_position_m":
            points[:, :2] = nominal_points[:, :2]
        p = ocp.parameters(cone(mu, ratio))
        p[len(cones):len(cones) + points.size] = points.ravel()
        if key == "cup_mass_factor":
            p[len(cones) + points.size:] = last_body(ocp.ff_model)
        return p

    return {key: float(grad @ (robust_p - without(key))) if np.ptp(u.bound(key, cups.mu)) > 0 else 0.0
            for key in RANGES}


def robust_meta(scenario: Scenario, cones: ConeSet, check: dict, t_e: float, t_e_nominal: float,
                costs: dict, tip: bool = True) -> dict:
    """plan.json's ``robust`` block."""
    u, mu = scenario.uncertainty, scenario.cups.mu
    ratios = np.asarray(check["constraint_ratio"]["non_slip_per_cup"], float)
    worst = int(np.argmax(ratios))
    binds = max(costs, key=costs.get) if max(costs.values()) > 0 else None
    return {"ranges": u.to_dict(mu), "worlds": len(cones), "t_e": t_e, "t_e_nominal": t_e_nominal,
            "t_e_ratio": t_e / t_e_nominal, "cost_s": t_e - t_e_nominal,
            "cost_first_order_s": costs, "binds": binds,
            "binds_as": None if binds is None else u.describe(binds, mu),
            "non_slip_per_cup": _per_cup(cones, ratios, np.max),
            "non_slip_per_world": ratios.tolist(), "world_labels": list(cones.worlds),
            "tightest_world": cones.label(worst),
            "torque_with_cup_mass_kg": heaviest_cups(scenario).cups.mass_kg,
            "cup_binding": ["tip" if t < m else "slip" for t, m in
                            zip(_per_cup(cones, cones.tip_ratio, np.min), _per_cup(cones, cones.mu, np.min))],
            "cup_cone_coefficient": _per_cup(cones, cones.coefficients(mu, tip), np.min)}


def last_body(model: RobotModel) -> np.ndarray:
    """(10,) the standard parameters of the last body (the tray with what it carries)."""
    return model.standard_parameters()[N_LINK_PARAMS * (N_JOINTS - 1):N_LINK_PARAMS * N_JOINTS]


def _per_cup(cones: ConeSet, values, reduce) -> list:
    values = np.asarray(values, float)
    return [float(reduce(values[cones.cups == i])) for i in np.unique(cones.cups)]
