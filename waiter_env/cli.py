"""Subcommands of waiter_env: check a scenario, hold the tray still in the plant."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .atomic import write_json
from .scenario import PAPER_SCENARIO, load_scenario


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="validate a scenario file and print its summary",
                       description="Validate a scenario TOML file.",
                       epilog="example: waiter scenario waiter_env/scenarios/paper.toml")
    p.add_argument("file", nargs="?", default=str(PAPER_SCENARIO))
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("hold", help="hold the tray level in the plant and report the cups' drift",
                       description="Hold the arm still at the path start under gravity compensation "
                                   "and PD, and report how far each cup drifts.",
                       epilog="example: waiter hold --seconds 2 --out logs/hold")
    add_scenario_option(p)
    p.add_argument("--seconds", type=float, default=2.0, help="simulated time, s")
    p.add_argument("--gui", action="store_true", help="open PyBullet's GUI")
    p.add_argument("--out", type=Path, default=None, help="folder for hold.json")
    p.set_defaults(func=cmd_hold)


def add_scenario_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=str(PAPER_SCENARIO), help="scenario TOML (default: the paper's)")


def cmd_scenario(args) -> int:
    scenario = load_scenario(args.file)
    path = scenario.wrist_path()
    print(f"{args.file}: valid. Path {path.length_m():.3f} m, {scenario.cups.count} cups, "
          f"mu = {scenario.cups.mu}, margin {scenario.limits.margin:.0%}")
    return 0


def cmd_hold(args) -> int:
    from .plant import Plant, PlantConfig

    scenario = load_scenario(args.scenario)
    model = scenario.robot_model()
    with Plant(scenario, PlantConfig(gui=args.gui)) as plant:
        q_ref = plant.q
        steps = int(round(args.seconds / plant.dt_s))
        for _ in tqdm(range(steps), desc="holding the tray", unit="step", mininterval=0.5):
            q, qd = plant.q, plant.qd
            plant.step(model.gravity_torque(q) + 4000.0 * (q_ref - q) - 40.0 * qd)
        slip = plant.cup_slip_m()
    result = {"seconds": args.seconds, "max_cup_slip_m": slip.tolist()}
    print(json.dumps(result))
    if args.out is not None:
        write_json(Path(args.out) / "hold.json", result)
    return 0 if np.all(slip < 1e-4) else 1
