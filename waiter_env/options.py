"""Command-line options the commands share: the scenario, the true robot, the plan's worlds."""
from __future__ import annotations

import argparse
import json

from .env.protocols import import_optional
from .errors import ScenarioError, WaiterError
from .scenario import PAPER_SCENARIO, Scenario, load_scenario


def register_modules(sub: argparse._SubParsersAction, names) -> None:
    """Let each of the modules ``names`` add its subcommands; skip a module whose package is absent."""
    for name in names:
        module = import_optional(name)
        if module is not None:
            module.register(sub)


def add_scenario_option(p: argparse.ArgumentParser, what: str = "scenario") -> None:
    """``--scenario FILE``, the paper's by default; ``what`` names it in the help ("nominal scenario")."""
    p.add_argument("--scenario", default=str(PAPER_SCENARIO), help=f"{what} TOML (default: the paper's)")


def add_truth_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--truth-seed", type=int, default=None, metavar="N",
                   help="simulate a seeded random true robot (waiter_env/robot/truth.py's ranges) instead of the "
                        "scenario's [truth]; only the plant sees it")


def with_truth_seed(scenario: Scenario, args) -> Scenario:
    """The scenario with ``--truth-seed``'s random truth, if the option was given."""
    seed = getattr(args, "truth_seed", None)
    if seed is None:
        return scenario
    if seed < 0:
        raise ScenarioError(f"--truth-seed must be >= 0, got {seed}")
    return scenario.with_random_truth(seed)


def add_plan_world_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None,
                   help="scenario TOML; must be the plan's own (default: the one the plan carries)")
    p.add_argument("--plant-scenario", default=None, metavar="FILE",
                   help="run the plan on another world on purpose (a lower mu, other masses): the plant "
                        "simulates FILE, the controller keeps the plan's scenario")
    add_truth_option(p)


def plan_worlds(plan, args) -> tuple[Scenario, Scenario]:
    """(the plan's scenario, the plant's world) for ``waiter run`` and ``waiter hil replay``.

    The plan carries its scenario; ``--scenario`` naming a different one is refused with the
    first differing field. ``--plant-scenario`` and ``--truth-seed`` change only the plant.
    """
    given = load_scenario(args.scenario) if args.scenario is not None else None
    try:
        scenario = plan.scenario()
    except WaiterError:
        if given is None:
            raise
        scenario = given
    if given is not None and (diff := scenario.first_difference(given)) is not None:
        section, key = diff.split(".")
        raise ScenarioError(f"--scenario {args.scenario} is not the plan's scenario: {diff} differs "
                            f"(plan {_short(scenario.to_dict()[section][key])}, given "
                            f"{_short(given.to_dict()[section][key])}); to run the plan on another world, "
                            f"pass --plant-scenario")
    plant = load_scenario(args.plant_scenario) if args.plant_scenario is not None else scenario
    return scenario, with_truth_seed(plant, args)


def _short(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."
