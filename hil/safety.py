"""Checks before anything is sent: every setpoint inside the joint, velocity and torque limits.

The checks themselves are ``waiter_env.checks``' (``waiter run`` refuses the same plans); here a
broken limit is a ``SafetyError``, the harness's refusal.
"""
from __future__ import annotations

from waiter_env import checks
from waiter_env.errors import WaiterError


class SafetyError(WaiterError, ValueError):
    """A plan breaks a limit, or drives would be enabled on a real bus without --real-bus."""


def check_setpoints(t_s, q, qd, tau, q_min_rad, q_max_rad, qd_max_rad_s, tau_max_nm) -> None:
    """``waiter_env.checks.check_setpoints`` with the torque, raising SafetyError."""
    try:
        checks.check_setpoints(t_s, q, qd, tau, q_min_rad, q_max_rad, qd_max_rad_s, tau_max_nm)
    except checks.LimitError as exc:
        raise SafetyError(str(exc)) from None


def check_plan(plan, model, tau_max_nm, qd_max_rad_s) -> None:
    """``check_setpoints`` for a waiter_env Trajectory against the model's joint limits."""
    try:
        checks.check_plan(plan, model, qd_max_rad_s, tau_max_nm)
    except checks.LimitError as exc:
        raise SafetyError(str(exc)) from None
