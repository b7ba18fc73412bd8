"""Subcommands of planners; each feature registers its own in its ``cli`` module."""
from __future__ import annotations

from waiter_env.options import register_modules

COMMAND_MODULES = ("planners.identification.cli", "planners.ocp.cli", "planners.rl.cli", "planners.bench.cli")


def register(sub) -> None:
    register_modules(sub, COMMAND_MODULES)
