"""``plan``: the waiter OCP (``problem.WaiterOcp``) solved, refined on the dense grid, checked and
described (the plan.json content), beside TOPP-RA's level tray and the level-tray OCP; and the
robust plan (``plan(..., robust=True)``, ``robust``)."""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from waiter_env.control import with_cup_payload
from waiter_env.errors import UnreachableError
from waiter_env.interrupts import noting_interrupts
from waiter_env.robot.model import RobotModel
from waiter_env.scenario import Scenario
from waiter_env.trajectory import Trajectory, dense_grid

from ..errors import PlanningError, PlanningTimeout
from ..toppra_baseline import BaselineError, LevelTrayPlan, plan_level_tray
from .alongside import ForkedCall, can_fork
from .check import check_trajectory
from .feasibility import holding_violation
from .nlp import X_DIM, TranscriptionCache
from .problem import OcpOptions, SolveReport, WaiterOcp
from .robust import range_costs, robust_cones, robust_meta, start_binding, worst_case, worst_case_baseline


def _ratio_overshoot(ratios: dict, family: str, tolerance: float) -> np.ndarray:
    """Per-row factor (<= 1) to tighten a family's node bounds by its dense-grid overshoot."""
    r = np.atleast_1d(np.asarray(ratios[family], float))
    return np.where(r > 1.0 + tolerance / 4, 1.0 / r, 1.0)


def solve_with_refinement(ocp: WaiterOcp, w0: np.ndarray, mu: float | None = None,
                          lam=None) -> tuple[list[SolveReport], dict]:
    """Solve (cold, or warm from the multipliers ``lam``), then tighten node bounds wherever the dense
    grid overshoots, re-solving warm."""
    reports = [ocp.solve(mu, w0, lam, desc="IPOPT")]
    _raise_unless_success(reports[-1], ocp)
    check = check_dense(ocp)
    for k in range(ocp.options.refinements):
        if check["max_ratio"] <= 1.0 + ocp.options.dense_tolerance / 4:
            break
        for family in ("joint_velocity", "wrist_acceleration", "torque", "non_slip"):
            ocp.tighten[family] = ocp.tighten[family] * _ratio_overshoot(check["node_family_ratios"], family,
                                                                        ocp.options.dense_tolerance)
        reports.append(ocp.resolve(mu, desc=f"IPOPT refine {k + 1}"))
        _raise_unless_success(reports[-1], ocp)
        check = check_dense(ocp)
    return reports, check


def check_dense(ocp: WaiterOcp) -> dict:
    """The dense-grid check of the last solution (see ``check.check_trajectory``)."""
    t, q, qd, qdd, x, nodes = ocp.dense_motion()
    return check_trajectory(ocp.scenario, ocp.model, t, q, qd, qdd, x, nodes[2],
                            mu=ocp.contact_coefficients(ocp.last["mu"]), figures=ocp.options.tilt,
                            figure_model=ocp.ff_model)


def _raise_unless_success(report: SolveReport, ocp: WaiterOcp) -> None:
    if not report.success:
        mode = "tilting" if ocp.options.tilt else "level-tray"
        raise PlanningError(f"IPOPT failed on the {mode} OCP: status {report.status} after "
                            f"{report.iterations} iterations (t_e = {report.t_e:.4f} s)")


@noting_interrupts()  # a Ctrl-C that CasADi swallows or turns into another error still ends it
def plan(scenario: Scenario, model: RobotModel | None = None, options: OcpOptions | None = None,
         on_solved: Callable[[Trajectory], None] | None = None,
         transcriptions: TranscriptionCache | None = None, robust: bool = False) -> Trajectory:
    """Plan the time-optimal waiter motion for a scenario (paper Sect. 3).

    Returns a Trajectory with the dense grid, tau_ff and ``meta`` (the plan.json content: scenario,
    t_e, solver report, constraint ratios on the dense grid, active fraction, tilt, cup v_max and
    a_max, and the t_e of the TOPP-RA level-tray baseline and of this OCP with the tray held level).

    Raises:
        PlanningError: unreachable path, infeasible limits (the arm cannot be held somewhere along the
            path, ``feasibility``) or an IPOPT failure (names the status).
        PlanningTimeout: planning took longer than ``options.max_wall_s``.
        KeyboardInterrupt: Ctrl-C, also where CasADi or SWIG swallowed it (``interrupt``).

    ``on_solved(trajectory)`` is called with the motion once the OCP is solved, before the
    level-tray check; its ``meta`` is filled in afterwards (``waiter plan`` draws meanwhile).
    ``transcriptions``: a cache that keeps the compiled OCP for the next plan (``WaiterOcp``).
    ``robust``: the constraints hold in every world of the scenario's ``[uncertainty]``
    (``planners.ocp.robust``); ``meta["robust"]`` compares it with the nominal plan.
    """
    options = options or OcpOptions()
    if robust:
        try:
            return plan_robust(scenario, model, options, on_solved, transcriptions)
        except UnreachableError as exc:
            raise PlanningError(f"unreachable path: {exc}") from None
    model = planning_model(scenario, model, options)
    t_start = time.perf_counter()
    deadline = None if options.max_wall_s is None else t_start + options.max_wall_s
    try:
        baseline, baseline_error = plan_level_tray(scenario, model), None
    except BaselineError as exc:
        baseline, baseline_error = None, str(exc)
    try:
        if baseline is None and (violation := holding_violation(scenario, model)) is not None:
            raise PlanningError(violation.message())
        ocp = WaiterOcp(scenario, model, options, transcriptions)
        ocp.deadline = deadline
        ocp.check_start()
        side = baseline_checks_alongside(scenario, model, options, baseline, deadline)
        try:
            reports, check = solve_with_refinement(ocp, ocp.initial_guess(baseline))
            traj = ocp.trajectory({})
            if on_solved is not None:
                on_solved(traj)
            checks = side.result()
        finally:
            side.cancel()
        meta = plan_meta(scenario, ocp, reports, check, baseline, checks, time.perf_counter() - t_start)
        meta["level_tray"]["toppra_error"] = baseline_error
        meta["cup_payload"] = options.cup_payload
        meta["cup_binding"] = scenario.cups.binding() if options.tip else ["slip"] * scenario.cups.count
        meta["cup_cone_coefficient"] = ocp.contact_coefficients(scenario.cups.mu).tolist()
        traj.meta = meta
        return traj.bind(scenario)
    except UnreachableError as exc:
        raise PlanningError(f"unreachable path: {exc}") from None


def planning_model(scenario: Scenario, model: RobotModel | None, options: OcpOptions) -> RobotModel:
    """The model ``plan`` plans on: ``model`` (default the scenario's), carrying the cups if asked."""
    model = model or scenario.robot_model()
    if options.cup_payload:
        model = with_cup_payload(model, scenario.cups)  # eq. (29) with the arm's load
    return model


def compile_ocp(scenario: Scenario, model: RobotModel | None = None, options: OcpOptions | None = None,
                transcriptions: TranscriptionCache | None = None) -> WaiterOcp:
    """The OCP ``plan`` would solve, built and compiled but not solved: its compiled C lands in the
    compile cache (``nlp.jit_cache_dir``), where the next process that plans it finds it."""
    options = options or OcpOptions()
    return WaiterOcp(scenario, planning_model(scenario, model, options), options, transcriptions)


def plan_robust(scenario: Scenario, model: RobotModel | None, options: OcpOptions, on_solved=None,
                transcriptions: TranscriptionCache | None = None) -> Trajectory:
    """``plan(..., robust=True)`` (``planners.ocp.robust``): the nominal OCP, then the one whose cones sit
    at every corner world and whose torques carry the heaviest cups, started at the nominal optimum."""
    u = scenario.uncertainty
    if u.is_empty:
        raise PlanningError(f"{scenario.source}: a robust plan needs an [uncertainty] section (ranges of mu, "
                            f"cup_mass_factor, cup_position_m, com_height_factor); this scenario has none")
    t_start = time.perf_counter()
    deadline = None if options.max_wall_s is None else t_start + options.max_wall_s
    base = model or scenario.robot_model()
    worst = worst_case(scenario)
    ff_model = planning_model(scenario, base, options)  # tau_ff: the nominal cups
    heavy_model = planning_model(worst, base, options)  # eq. (29) with the heaviest cups
    cones = robust_cones(scenario)
    nominal = WaiterOcp(scenario, ff_model, options, transcriptions)
    nominal.check_start()
    ocp = WaiterOcp(scenario, heavy_model.with_cup_points(cones.points_m), options, transcriptions,
                    cones=cones, ff_model=ff_model)
    try:
        ocp.check_start()
    except PlanningError as exc:
        raise PlanningError(f"{exc} in a world of the uncertainty ranges ({start_binding(exc, scenario, cones)})") \
            from None
    baseline = worst_case_baseline(scenario, worst, heavy_model, options.t_e_bounds_s[1])
    nominal.deadline = ocp.deadline = deadline
    side = baseline_checks_alongside(worst, heavy_model, options, baseline, deadline)
    try:
        nominal_reports, _ = solve_with_refinement(nominal, nominal.initial_guess(baseline))
        reports, check = solve_with_refinement(ocp, nominal.last["w"], lam=ocp.multipliers_from(nominal))
        traj = ocp.trajectory({})
        if on_solved is not None:
            on_solved(traj)
        costs = range_costs(ocp, scenario)
        checks = side.result()
    finally:
        side.cancel()
    meta = plan_meta(scenario, ocp, reports, check, baseline, checks, time.perf_counter() - t_start)
    meta["level_tray"]["planned_for"] = "the worst case: lowest mu, heaviest cups"
    meta["cup_payload"] = options.cup_payload
    meta["robust"] = robust_meta(scenario, cones, check, reports[-1].t_e, nominal_reports[-1].t_e, costs,
                                 options.tip)
    meta["robust"]["nominal_solves"] = [{"status": r.status, "iterations": r.iterations, "wall_s": r.wall_s}
                                        for r in nominal_reports]
    meta["constraint_ratio"]["non_slip_per_cup"] = meta["robust"]["non_slip_per_cup"]
    meta["cup_binding"] = meta["robust"]["cup_binding"]
    meta["cup_cone_coefficient"] = meta["robust"]["cup_cone_coefficient"]
    traj.meta = meta
    return traj.bind(scenario)


def baseline_checks_alongside(scenario, model, options: OcpOptions, baseline: LevelTrayPlan | None,
                              deadline: float | None) -> ForkedCall:
    """``baseline_checks`` started in a forked child, beside the tilting OCP's solve (``alongside``:
    they need TOPP-RA's motion alone) when the level-tray OCP is asked for; inline at ``result()``
    otherwise (the ratios alone take a quarter second: not worth a process in a bench worker), where
    fork is not the platform's way, or without a TOPP-RA motion. The child shows no progress bar:
    the solve's is the one on screen."""
    if baseline is None or not options.level_check or not can_fork():
        return ForkedCall.inline(baseline_checks, scenario, model, options, baseline, deadline)
    return ForkedCall(baseline_checks, scenario, model, replace(options, progress=False), baseline, deadline)


def baseline_checks(scenario, model, options: OcpOptions, baseline: LevelTrayPlan | None,
                    deadline: float | None) -> dict:
    """What the plan reports of its level-tray baseline in the world TOPP-RA planned for:
    {"level": ``level_check``, "toppra_ratio": TOPP-RA's dense-grid constraint ratios or None}."""
    return {"level": level_check(scenario, model, options, baseline, deadline),
            "toppra_ratio": None if baseline is None else baseline_check(scenario, model, baseline)["constraint_ratio"]}


def level_check(scenario, model, options: OcpOptions, baseline: LevelTrayPlan | None,
                deadline: float | None) -> dict | None:
    """The level-tray OCP beside TOPP-RA, or why it did not run. It only checks the baseline, so it
    neither runs without one (TOPP-RA found the level tray infeasible: IPOPT would wander) nor
    fails the plan when IPOPT fails on it; running out of time still ends the plan."""
    if not options.level_check:
        return None
    if baseline is None:
        return _level_not_run("not run: TOPP-RA found no level-tray motion")
    try:
        return level_tray_ocp(scenario, model, options, baseline, deadline)
    except PlanningTimeout:
        raise
    except PlanningError as exc:
        return _level_not_run(f"failed: {exc}")


def _level_not_run(status: str) -> dict:
    return {"t_e": None, "status": status, "iterations": 0, "constraint_ratio": None}


def level_tray_ocp(scenario, model, options: OcpOptions, baseline: LevelTrayPlan | None,
                   deadline: float | None = None) -> dict:
    """The same OCP with the tray held level (the check against TOPP-RA): t_e and status."""
    # CasADi's VM, not compiled C: gcc takes ~1 s, and the s-only problem converges in ~15 iterations,
    # which cost 0.3 s more on the VM (break-even near 30 iterations)
    ocp = WaiterOcp(scenario, model, replace(options, tilt=False, compile=False))
    ocp.deadline = deadline
    reports, check = solve_with_refinement(ocp, ocp.initial_guess(baseline))
    return {"t_e": reports[-1].t_e, "status": reports[-1].status,
            "iterations": sum(r.iterations for r in reports), "wall_s": sum(r.wall_s for r in reports),
            "constraint_ratio": check["constraint_ratio"]}


def baseline_check(scenario: Scenario, model: RobotModel, baseline: LevelTrayPlan) -> dict:
    """Dense-grid constraint ratios of the TOPP-RA level-tray motion (no jerk: TOPP-RA has none)."""
    dt = scenario.plant.dt_s
    t = dense_grid(baseline.t_e, dt)
    s, sd, sdd = baseline.sample(t)
    q, qd, qdd = baseline.joint_trajectory(t)
    x = np.zeros((len(t), X_DIM))
    x[:, 0], x[:, 4], x[:, 8] = s, sd, sdd
    return check_trajectory(scenario, model, t, q, qd, qdd, x, None, figures=False)


def plan_meta(scenario, ocp: WaiterOcp, reports, check, baseline: LevelTrayPlan | None, checks: dict,
              wall_s: float) -> dict:
    """The plan.json content; ``checks``: ``baseline_checks`` of the world TOPP-RA planned for."""
    last = reports[-1]
    t_e = last.t_e
    level = checks["level"] or {"t_e": None, "status": "not run", "iterations": 0, "constraint_ratio": None}
    toppra_t_e = baseline.t_e if baseline is not None else None
    toppra_ratio = checks["toppra_ratio"]
    return {
        "scenario": scenario.to_dict(),
        "t_e": t_e,
        "solver": {"name": "ipopt", "interface": "casadi.nlpsol", "linear_solver": "mumps",
                   "status": last.status, "success": last.success,
                   "iterations": sum(r.iterations for r in reports),
                   "solves": [{"status": r.status, "iterations": r.iterations, "wall_s": r.wall_s, "t_e": r.t_e}
                              for r in reports],
                   "ipopt_wall_s": sum(r.wall_s for r in reports), "build_s": ocp.build_s,
                   "wall_s": wall_s},
        "ocp": {"n_intervals": ocp.n, "k_jerk": ocp.k_jerk, "margin": ocp.margin,
                "coulomb_smoothing_rad_s": ocp.options.coulomb_smoothing_rad_s,
                "node_tightening": {k: v.tolist() for k, v in ocp.tighten.items()},
                "boundary": "start fixed: path start, tray level, yaw in the arm plane, at rest; "
                            "end: s = 1 at rest, tray normal vertical, yaw free"},
        "constraint_ratio": check["constraint_ratio"],
        "active_fraction": check["active_fraction"],
        "tilt_max_deg": check["tilt_max_deg"],
        "tilt_end_deg": check["tilt_end_deg"],
        "cup_v_max_m_s": check["cup_v_max_m_s"],
        "cup_a_max_m_s2": check["cup_a_max_m_s2"],
        "paper": {"t_e": 1.35, "tilt_max_deg": 75.0, "cup_v_max_m_s": 6.2, "cup_a_max_m_s2": 27.0},
        "level_tray": {"toppra_t_e": toppra_t_e, "toppra_wall_s": baseline.solve_s if baseline else None,
                       "toppra_constraint_ratio": toppra_ratio,
                       "ocp_t_e": level["t_e"], "ocp_status": level["status"],
                       "ocp_iterations": level["iterations"], "ocp_constraint_ratio": level["constraint_ratio"],
                       "ocp_vs_toppra": _relative(level["t_e"], toppra_t_e),
                       "time_gained_by_tilting_s": None if toppra_t_e is None else toppra_t_e - t_e,
                       "time_gained_by_tilting": None if toppra_t_e is None else 1.0 - t_e / toppra_t_e},
    }


def _relative(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a / b - 1.0
