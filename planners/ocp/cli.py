"""`waiter plan`: the time-optimal waiter trajectory (paper Sect. 3) with its TOPP-RA baseline."""
from __future__ import annotations

import argparse
from pathlib import Path

from waiter_env.atomic import check_output_folder
from waiter_env.errors import WaiterError
from waiter_env.options import add_scenario_option
from waiter_env.scenario import N_INTERVALS_RANGE, load_scenario


class PlanOptionError(WaiterError, ValueError):
    """A `waiter plan` option is out of range."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan", help="plan the time-optimal waiter motion (CasADi + IPOPT) and its level-tray baseline",
        description="Solve the paper's OCP (eqs. 20-33) by direct multiple shooting and write the trajectory "
                    "file (plan.npz + plan.json) and the plots of Figs. 4-10 into --out.",
        epilog="example: waiter plan --out logs/plan --model logs/identified.json")
    add_scenario_option(p)
    p.add_argument("--model", default=None, help="identified model (identified.json); default: nominal URDF model")
    p.add_argument("--out", type=Path, default=Path("logs/plan"), help="output folder (default logs/plan)")
    p.add_argument("--mu", type=float, default=None,
                   help="cup friction coefficient, known exactly: the scenario's uncertainty.mu range is dropped "
                        "(default: the scenario's mu)")
    p.add_argument("--intervals", type=int, default=None, help="shooting intervals (default: the scenario's, 250)")
    p.add_argument("--k-jerk", type=float, default=None,
                   help="weight k of u^T u in the cost, eq. (23) (default: the scenario's, the paper's 1e-5)")
    p.add_argument("--no-cup-payload", action="store_true",
                   help="leave the cups out of the torque constraint (eq. 29) and tau_ff (default: they load the tray)")
    p.add_argument("--robust", action="store_true",
                   help="hold the non-slip, tip-over and torque constraints in every world of the scenario's "
                        "[uncertainty] ranges (lowest mu, each cup's position box and height range, heaviest cups); "
                        "plan.json compares it with the nominal plan")
    p.add_argument("--no-level-check", action="store_true",
                   help="skip the level-tray OCP that checks the TOPP-RA baseline")
    p.add_argument("--no-plots", action="store_true", help="write no PNG figures")
    p.add_argument("--max-wall-s", type=float, default=120.0, metavar="S",
                   help="give up after S seconds of planning: one line and exit 1 (default 120)")
    p.set_defaults(func=cmd_plan)


def cmd_plan(args) -> int:
    from waiter_env.robot.identified import identified_model

    from .planning import OcpOptions, plan
    from .alongside import PlotsAlongside

    check_output_folder(args.out)
    scenario = load_scenario(args.scenario)
    if args.mu is not None:
        if not args.mu > 0:
            raise PlanOptionError(f"--mu must be > 0, got {args.mu}")
        # planned for this mu as if known exactly: its [uncertainty] range, if any, goes
        ranges = {k: v for k, v in scenario.to_dict()["uncertainty"].items() if k != "mu"}
        scenario = scenario.replace(cups__mu=args.mu, uncertainty=ranges)
    if args.k_jerk is not None:
        if not (args.k_jerk >= 0 and args.k_jerk < float("inf")):
            raise PlanOptionError(f"--k-jerk must be a finite number >= 0, got {args.k_jerk}")
        scenario = scenario.replace(ocp__k_jerk=args.k_jerk)
    low, high = N_INTERVALS_RANGE
    if args.intervals is not None and not low <= args.intervals <= high:
        raise PlanOptionError(f"--intervals must be in {low}..{high}, got {args.intervals}")
    if not args.max_wall_s > 0:
        raise PlanOptionError(f"--max-wall-s must be > 0, got {args.max_wall_s}")
    nominal = scenario.robot_model()
    model = identified_model(nominal, args.model) if args.model else nominal
    options = OcpOptions(n_intervals=args.intervals, level_check=not args.no_level_check,
                         cup_payload=not args.no_cup_payload, max_wall_s=args.max_wall_s)
    out = Path(args.out)
    plots = None if args.no_plots else PlotsAlongside(scenario, model, out)
    try:
        traj = plan(scenario, model, options, on_solved=plots.start if plots else None, robust=args.robust)
        traj.meta["model"] = str(args.model) if args.model else "nominal"
        traj.save(out / "plan.npz")
        if plots is not None:
            plots.finish()
    finally:
        if plots is not None:
            plots.discard()
    print(summary(traj.meta, out))
    return 0


def summary(meta: dict, out: Path) -> str:
    """A few lines: t_e against the baselines, the worst constraint ratios and the paper's figures."""
    r, lv = meta["constraint_ratio"], meta["level_tray"]
    lines = [f"plan: {out / 'plan.npz'}  t_e = {meta['t_e']:.4f} s  ({meta['solver']['status']}, "
             f"{meta['solver']['iterations']} IPOPT iterations, {meta['solver']['wall_s']:.1f} s)"]
    if lv.get("toppra_t_e") is not None:
        ocp_level = f"{lv['ocp_t_e']:.4f} s" if lv.get("ocp_t_e") is not None else "not run"
        lines.append(f"level tray: TOPP-RA t_e = {lv['toppra_t_e']:.4f} s, level OCP t_e = {ocp_level}; "
                     f"tilting gains {lv['time_gained_by_tilting_s']:.3f} s ({lv['time_gained_by_tilting']:.1%})")
    lines.append("constraint ratios (dense grid, 90 % limits): " + ", ".join(
        f"{k} {r[k]:.4f}" for k in ("joint_velocity", "torque", "non_slip", "acceleration", "jerk") if k in r))
    if "robust" in meta:
        rb = meta["robust"]
        lines.append(f"robust over {rb['worlds']} worlds: t_e {rb['t_e']:.4f} s against the nominal plan's "
                     f"{rb['t_e_nominal']:.4f} s (x{rb['t_e_ratio']:.3f}); "
                     + (f"{rb['binds_as']} binds" if rb["binds"] else "no range costs time")
                     + " (first-order shares: " + ", ".join(f"{k} {1e3 * v:.1f} ms"
                                                            for k, v in rb["cost_first_order_s"].items()) + ")")
    lines.append(f"active {meta['active_fraction']:.1%} of the motion; tilt max {meta['tilt_max_deg']:.1f} deg "
                 f"(paper 75), cup v_max {meta['cup_v_max_m_s']:.2f} m/s (6.2), a_max {meta['cup_a_max_m_s2']:.1f} "
                 f"m/s^2 (27), t_e paper 1.35 s")
    return "\n".join(lines)
