"""``waiter run``: execute a plan and write run_trace.npz, run.json and the Figs. 12-13 plots."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import write_json, write_npz
from .control import CascadedPDGains, ControlError, FeedForward, feedforward_model
from .protocols import make_backend
from .run import execute_plan
from .run_plots import plot_slip, plot_torques, plot_tracking_error
from .scenario import Scenario, load_scenario
from .trajectory import Trajectory


def plan_scenario(plan: Trajectory, override: str | None) -> Scenario:
    """The scenario to run in: --scenario, else the plan's sidecar, else the paper's."""
    return load_scenario(override) if override is not None else plan.scenario()


def run_one(plan: Trajectory, scenario: Scenario, kind: str, args, out: Path) -> dict:
    """Execute the plan with the feed-forward ``kind``; write the run's files to ``out``."""
    nominal = scenario.robot_model()
    cups = None if args.no_cup_payload else scenario.cups
    ff = FeedForward(feedforward_model(nominal, kind, args.model, cups=cups))
    if not args.bandwidth > 0:
        raise ControlError(f"--bandwidth must be > 0 rad/s, got {args.bandwidth}")
    gains = CascadedPDGains.for_model(scenario.robot_model(friction=False), plan.q[0],
                                      bandwidth_rad_s=args.bandwidth)
    if args.settle < 0:
        raise ControlError(f"--settle must be >= 0 s, got {args.settle}")
    backend = make_backend(args.backend, scenario, gains=gains, q0=plan.q[0])
    try:
        trace = execute_plan(plan, backend, ff, settle_s=args.settle, seed=args.seed)
    finally:
        backend.close()
    tau_max = np.asarray(scenario.limits.tau_max_nm, float)
    summary = {"plan": str(args.plan), "feedforward": kind, "model": None if kind != "identified" else str(args.model),
               "cup_payload_in_feedforward": cups is not None, "bandwidth_rad_s": args.bandwidth,
               "backend": args.backend, "scenario": scenario.source, "settle_s": args.settle,
               **trace.summary(tau_max), "backend_info": trace.info}
    write_npz(out / "run_trace.npz", **trace.arrays())
    write_json(out / "run.json", summary)
    label = {"identified": "identified feed-forward", "nominal": "nominal feed-forward", "none": "PD alone"}[kind]
    plot_torques(trace, tau_max, out / "run_torques.png",
                 f"motor torques, {label}: applied (solid), feed-forward (dashed)")
    plot_tracking_error(trace, out / "run_tracking_error.png", f"joint tracking errors, {label}")
    plot_slip(trace, out / "run_slip.png", f"cup slip on the tray, {label}")
    return summary


def run_command(args) -> int:
    plan = Trajectory.load(args.plan)
    scenario = plan_scenario(plan, args.scenario)
    kind = args.feedforward or ("identified" if args.model is not None else "nominal")
    results = {kind: run_one(plan, scenario, kind, args, Path(args.out))}
    if args.compare:
        others = [k for k in ("identified", "nominal", "none") if k != kind and (k != "identified" or args.model)]
        for other in others:
            results[other] = run_one(plan, scenario, other, args, Path(args.out) / other)
        write_json(Path(args.out) / "compare.json", {k: _headline(v) for k, v in results.items()})
    for k, v in results.items():
        print(json.dumps({"feedforward": k, **_headline(v)}))
    return 0


def _headline(summary: dict) -> dict:
    keys = ("max_tracking_error_rad", "max_cup_slip_m", "saturated_steps", "max_torque_ratio")
    return {k: summary[k] for k in keys}
