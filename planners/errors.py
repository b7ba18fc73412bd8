"""Errors of planning that reach the user as one line (``waiter_env.errors.WaiterError``)."""
from __future__ import annotations

from waiter_env.errors import WaiterError


class PlanningError(WaiterError):
    """The OCP could not be solved: infeasible limits, an unreachable path or an IPOPT failure."""


class PlanningTimeout(PlanningError):
    """Planning ran out of its wall-time budget (``OcpOptions.max_wall_s``): a failed check, exit 1."""

    exit_code = 1
