"""``waiter run``: execute a plan and write run_trace.npz, run.json and the Figs. 12-13 plots."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..atomic import write_json, write_npz
from ..checks import check_plan, failures, outcome_checks
from ..console import json_line
from ..control import CascadedPDGains, ControlError, FeedForward, feedforward_model, with_cup_payload
from ..env.protocols import make_backend
from ..options import plan_worlds
from ..robot.truth import true_robot_model
from ..scenario import Scenario
from ..trajectory import Trajectory
from .execute import execute_plan
from .plots import plot_compare_tracking_error, plot_slip, plot_torques, plot_tracking_error


def torques_on_true_robot(plan: Trajectory, scenario: Scenario) -> dict:
    """What the plan really asks of the simulated robot: inverse dynamics of plant.urdf (truth
    applied, true friction) carrying the cups, on the plan's grid, against the full Table 3 limits.
    A judge's figure: the planner never sees this model."""
    true = with_cup_payload(true_robot_model(scenario), scenario.cups)
    tau = true.inverse_dynamics(plan.q, plan.qd, plan.qdd)
    ratio = np.abs(tau).max(axis=0) / np.asarray(scenario.limits.tau_max_nm, float)
    return {"max_torque_ratio": ratio.tolist(), "within_limits": bool(np.all(ratio <= 1.0)),
            "model": "plant.urdf with the true friction and the cups as a rigid payload"}


def run_one(plan: Trajectory, scenario: Scenario, plant: Scenario, kind: str, args, out: Path) -> dict:
    """Execute the plan with the feed-forward ``kind`` on the world ``plant`` (the plan's own
    scenario unless --plant-scenario or --truth-seed); write the run's files to ``out``."""
    nominal = scenario.robot_model()
    cups = None if args.no_cup_payload else scenario.cups
    ff = FeedForward(feedforward_model(nominal, kind, args.model, cups=cups))
    if not args.bandwidth > 0:
        raise ControlError(f"--bandwidth must be > 0 rad/s, got {args.bandwidth}")
    gains = CascadedPDGains.for_model(scenario.robot_model(friction=False), plan.q[0],
                                      bandwidth_rad_s=args.bandwidth)
    if args.settle < 0:
        raise ControlError(f"--settle must be >= 0 s, got {args.settle}")
    backend = make_backend(args.backend, plant, gains=gains, q0=plan.q[0],
                           cup_rotation=bool(getattr(args, "cup_rotation", False)))
    try:
        trace = execute_plan(plan, backend, ff, settle_s=args.settle, seed=args.seed)
    finally:
        backend.close()
    tau_max = np.asarray(scenario.limits.tau_max_nm, float)
    summary = {"plan": str(args.plan), "feedforward": kind, "model": None if kind != "identified" else str(args.model),
               "cup_payload_in_feedforward": cups is not None, "bandwidth_rad_s": args.bandwidth,
               "backend": args.backend, "scenario": scenario.source, "scenario_sha256": scenario.sha256(),
               "plant_scenario": plant.source, "plant_scenario_sha256": plant.sha256(), "settle_s": args.settle,
               **trace.summary(tau_max), "backend_info": trace.info}
    summary["checks"] = outcome_checks(summary["max_cup_slip_m"], trace.cup_fell, trace.q, nominal.q_min_rad,
                                       nominal.q_max_rad, summary["saturated_steps"], qd=trace.qd,
                                       qd_max_rad_s=scenario.limits.qd_max_rad_s)
    summary["ok"] = all(c["ok"] for c in summary["checks"].values())
    write_npz(out / "run_trace.npz", **trace.arrays())
    summary["plant_urdf"] = str(plant.write_plant_urdf(out))
    summary["truth"] = plant.truth_report()
    summary["plan_on_true_robot"] = torques_on_true_robot(plan, plant)
    write_json(out / "run.json", summary)
    label = {"identified": "identified feed-forward", "nominal": "nominal feed-forward", "none": "PD alone"}[kind]
    plot_torques(trace, tau_max, out / "run_torques.png",
                 f"motor torques, {label}: applied (solid), feed-forward (dashed)")
    plot_tracking_error(trace, out / "run_tracking_error.png", f"joint tracking errors, {label}")
    plot_slip(trace, out / "run_slip.png", f"cup slip on the tray, {label}")
    return summary


def run_command(args) -> int:
    """Run the plan; exit 1 when a check of the requested run failed (the --compare runs are
    recorded, not judged)."""
    plan = Trajectory.load(args.plan)
    scenario, plant = plan_worlds(plan, args)
    check_plan(plan, scenario.robot_model(), scenario.limits.qd_max_rad_s)
    kind = args.feedforward or ("identified" if args.model is not None else "nominal")
    results = {kind: run_one(plan, scenario, plant, kind, args, Path(args.out))}
    if args.compare:
        others = [k for k in ("identified", "nominal", "none") if k != kind and (k != "identified" or args.model)]
        for other in others:
            results[other] = run_one(plan, scenario, plant, other, args, Path(args.out) / other)
        write_json(Path(args.out) / "compare.json", {k: _headline(v) for k, v in results.items()})
        dirs = {k: Path(args.out) if k == kind else Path(args.out) / k for k in results}
        plot_compare_tracking_error(dirs, Path(args.out) / "compare_tracking_error.png",
                                    f"joint tracking errors of {Path(args.plan).name} on the {args.backend} backend")
    # one JSON document: the requested run, and the --compare runs under "compare"
    document = {"feedforward": kind, **_headline(results[kind])}
    if args.compare:
        document["compare"] = {k: _headline(v) for k, v in results.items() if k != kind}
    print(json_line(document))
    for line in failures(results[kind]["checks"]):
        print(f"waiter run: check failed: {line}", file=sys.stderr)
    return 0 if results[kind]["ok"] else 1


def _headline(summary: dict) -> dict:
    keys = ("max_tracking_error_rad", "max_cup_slip_m", "saturated_steps", "max_torque_ratio", "ok")
    return {k: summary[k] for k in keys}
