"""Subcommands of waiter_env: check a scenario, hold the tray still, execute a plan in the plant."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .atomic import check_output_folder, write_json
from .console import json_line
from .control import DEFAULT_BANDWIDTH_RAD_S, FEEDFORWARD_KINDS
from .errors import ScenarioError
from .options import (add_plan_world_options, add_scenario_option, add_truth_option,  # noqa: F401 (shared)
                      plan_worlds, register_modules, with_truth_seed)
from .scenario import PAPER_SCENARIO, load_scenario

HOLD_MAX_S = 3600.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="validate a scenario file and print its summary",
                       description="Validate a scenario TOML file.",
                       epilog="example: waiter scenario waiter_env/scenarios/paper.toml")
    p.add_argument("file", nargs="?", default=str(PAPER_SCENARIO))
    add_truth_option(p)
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("hold", help="hold the tray level in the plant and report the cups' drift",
                       description="Hold the arm still at the path start under gravity compensation "
                                   "and PD, and report how far each cup drifts.",
                       epilog="example: waiter hold --seconds 2 --out logs/hold")
    add_scenario_option(p)
    add_truth_option(p)
    p.add_argument("--seconds", type=float, default=2.0, help="simulated time, s")
    p.add_argument("--gui", action="store_true", help="open PyBullet's GUI")
    p.add_argument("--out", type=Path, default=None, help="folder for hold.json")
    p.set_defaults(func=cmd_hold)

    p = sub.add_parser("run", help="execute a plan in the plant with feed-forward and cascaded PD",
                       description="Execute PLAN.npz at 400 us with the model-based feed-forward of "
                                   "eq. (11) plus cascaded PD, and write run_trace.npz, run.json and "
                                   "the plots of Figs. 12-13 to --out.",
                       epilog="examples:\n  waiter run logs/plan/plan.npz --out logs/run\n"
                              "  waiter run logs/plan/plan.npz --model logs/identified.json --compare --out logs/run",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plan", type=Path, help="trajectory file (.npz with its .json sidecar)")
    p.add_argument("--out", type=Path, default=Path("logs/run"), help="output folder (default: logs/run)")
    p.add_argument("--feedforward", choices=FEEDFORWARD_KINDS, default=None,
                   help="model of the feed-forward (default: identified with --model, else nominal)")
    p.add_argument("--model", type=Path, default=None, help="identified.json for --feedforward identified")
    p.add_argument("--no-cup-payload", action="store_true",
                   help="leave the cups out of the feed-forward model")
    p.add_argument("--bandwidth", type=float, default=DEFAULT_BANDWIDTH_RAD_S,
                   help=f"closed-loop bandwidth of the cascaded PD, rad/s (default {DEFAULT_BANDWIDTH_RAD_S:g})")
    p.add_argument("--backend", default="sim", help="backend name: sim or hil (default sim)")
    p.add_argument("--settle", type=float, default=0.2, help="hold the end for this long, s (default 0.2)")
    p.add_argument("--compare", action="store_true",
                   help="also run the other feed-forwards (identified if --model, nominal, none) into subfolders")
    p.add_argument("--seed", type=int, default=0, help="seed of the backend's measurement noise")
    p.add_argument("--cup-rotation", action="store_true",
                   help="let the cups tip and spin (as [plant] cup_rotation = true; a step costs several times more)")
    add_plan_world_options(p)
    p.set_defaults(func=cmd_run)


def cmd_scenario(args) -> int:
    scenario = with_truth_seed(load_scenario(args.file), args)
    path = scenario.wrist_path()
    truth = "the nominal model" if scenario.truth.is_nominal else scenario.truth_report()["source"]
    print(f"{args.file}: valid. Path {path.length_m():.3f} m, {scenario.cups.count} cups, "
          f"mu = {scenario.cups.mu}, margin {scenario.limits.margin:.0%}; the plant simulates {truth}")
    return 0


def cmd_hold(args) -> int:
    from .plant.simulation import Plant, PlantConfig

    if not 0 < args.seconds <= HOLD_MAX_S:
        raise ScenarioError(f"--seconds must be in (0, {HOLD_MAX_S:g}] s, got {args.seconds}")
    if args.out is not None:
        check_output_folder(args.out)
    scenario = with_truth_seed(load_scenario(args.scenario), args)
    model = scenario.robot_model()
    with Plant(scenario, PlantConfig(gui=args.gui)) as plant:
        q_ref = plant.q
        steps = int(round(args.seconds / plant.dt_s))
        for _ in tqdm(range(steps), desc="holding the tray", unit="step", mininterval=0.5):
            q, qd = plant.q, plant.qd
            plant.step(model.gravity_torque(q) + 4000.0 * (q_ref - q) - 40.0 * qd)
        slip = plant.cup_slip_m()
    result = {"seconds": args.seconds, "max_cup_slip_m": slip.tolist()}
    print(json_line(result))
    if args.out is not None:
        scenario.write_plant_urdf(args.out)
        write_json(Path(args.out) / "hold.json", {**result, "truth": scenario.truth_report()})
    return 0 if np.all(slip < 1e-4) else 1


def cmd_run(args) -> int:
    from .run.cli import run_command

    return run_command(args)
