"""Subcommands of planners; each feature registers its own in its ``cli`` module."""
from __future__ import annotations

import importlib

COMMAND_MODULES = ("planners.identification.cli", "planners.plan_cli", "planners.rl_cli")


def register(sub) -> None:
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not (name == exc.name or name.startswith(exc.name + ".")):
                raise  # a real import error inside an existing module
            continue
        module.register(sub)
