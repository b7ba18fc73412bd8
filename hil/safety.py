"""Checks before anything is sent: every setpoint inside the joint, velocity and torque limits."""
from __future__ import annotations

import numpy as np

from waiter_env.errors import WaiterError


class SafetyError(WaiterError, ValueError):
    """A plan breaks a limit, or drives would be enabled on a real bus without --real-bus."""


def check_setpoints(t_s, q, qd, tau, q_min_rad, q_max_rad, qd_max_rad_s, tau_max_nm) -> None:
    """Refuse the first sample (in time) that breaks a limit, naming the sample, joint and value.

    Arrays (m, 6) on the times t_s (m,); limits (6,). Non-finite values count as breaking a limit.
    """
    checks = (("position", q, lambda v: (v < q_min_rad) | (v > q_max_rad),
               lambda j: f"[{q_min_rad[j]:.4f}, {q_max_rad[j]:.4f}] rad"),
              ("velocity", qd, lambda v: np.abs(v) > qd_max_rad_s, lambda j: f"+-{qd_max_rad_s[j]:.4g} rad/s"),
              ("torque", tau, lambda v: np.abs(v) > tau_max_nm, lambda j: f"+-{tau_max_nm[j]:.4g} N m"))
    first = None
    for name, values, broken, limit in checks:
        values = np.asarray(values, float)
        bad = broken(values) | ~np.isfinite(values)
        if bad.any():
            k, j = np.argwhere(bad)[0]
            if first is None or k < first[0]:
                first = (k, j, name, values[k, j], limit(j))
    if first is not None:
        k, j, name, value, limit = first
        raise SafetyError(f"setpoint refused: sample {k} (t = {t_s[k]:.4f} s), joint {j + 1}: {name} "
                          f"{value:.6g} outside {limit}")


def check_plan(plan, model, tau_max_nm, qd_max_rad_s) -> None:
    """``check_setpoints`` for a waiter_env Trajectory against the model's joint limits."""
    check_setpoints(plan.t, plan.q, plan.qd, plan.tau_ff, np.asarray(model.q_min_rad), np.asarray(model.q_max_rad),
                    np.asarray(qd_max_rad_s, float), np.asarray(tau_max_nm, float))
