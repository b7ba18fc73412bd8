"""WaiterEnv's reward and termination, as pure functions of one control step's outcome.

Reward per control step (weights in ``RewardConfig``):

    r =  progress * (s_new - s_old)                       progress along the path (10 in total)
       - time_cost_per_s * control_dt                      time cost (1 per second)
       - slip_per_mm * sum_i max(0, slip_i_new - slip_i_old) / 1 mm
       - limit * (sum_j max(0, qd_ratio_j - 1) + sum_i max(0, stick_ratio_i - 1)
                  + fraction of inner steps with a saturated torque)
       + success_bonus   on success
       - failure_penalty on failure

Termination (``TerminationConfig``):
  success: s >= 1 - s_tol at rest (|p_dot| <= rest_p_dot, |p_ddot| <= rest_p_ddot, plant
           |qd| <= rest_qd_rad_s), every cup within success_slip_m of its start, and a legal
           motion: no joint velocity above its full limit and no torque cut at its limit since
           reset (``checks.motion_within_limits``);
  failure: a cup slipped more than failure_slip_m or fell, a joint left its position limits, s
           passed 1 + path_margin, the path point is out of reach, or (torque mode) the wrist
           strayed more than max_path_deviation_m from the path;
  truncation: t reached ``EnvConfig.max_episode_s`` (10 s).

Trying must pay: no way to end an episode scores better than a slow success.
  - s cannot go below 0: the jerk mode's chain stops at the path's start (s_dot, s_ddot held
    >= 0 there), and the torque mode's s is a projection onto [0, 1]. So backing off the path,
    the cheapest ending a policy found before (issue 14), does not exist, and the progress terms
    of an episode sum to progress * s_end >= 0.
  - Every ending that is not a success then returns at most
        R_end <= progress * (1 + path_margin) - min(failure_penalty, time_cost_per_s * max_episode_s)
    (a failure pays failure_penalty, a time-out the full time cost), 10.05 - 10 = 0.05 with
    the defaults, while a success at t_e returns
        R_success = progress + success_bonus - time_cost_per_s * t_e - slip and limit terms,
    20 - t_e - (slip, limits) with the defaults: every success within the 10 s limit whose slip
    and limit terms stay below 9.95 beats every other ending. The naive slow motion of
    ``waiter bench`` (6.5 s) returns 13.2 on the paper's world; standing still or pushing
    backwards times out at -10, quitting by sliding the cups returns -79 or less
    (tests/waiter_env/test_env_conventions.py).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..checks import SLIP_LIMIT_M
from ..errors import WaiterError


class RewardConfigError(WaiterError, ValueError):
    """A reward weight or a termination threshold is out of range."""


def _check_fields(obj, positive: tuple[str, ...] = ()) -> None:
    """Every field a finite number >= 0 (> 0 for ``positive``)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        ok = isinstance(value, (int, float)) and math.isfinite(value) and value >= 0
        if not ok or (f.name in positive and value == 0):
            bound = "> 0" if f.name in positive else ">= 0"
            raise RewardConfigError(f"{type(obj).__name__}.{f.name} must be a finite number {bound}, got {value!r}")


@dataclass(frozen=True)
class RewardConfig:
    """Reward weights (see the module docstring), each a finite number >= 0."""

    progress: float = 10.0
    time_cost_per_s: float = 1.0
    slip_per_mm: float = 1.0
    limit: float = 1.0
    success_bonus: float = 10.0
    failure_penalty: float = 10.0

    def __post_init__(self):
        _check_fields(self)

    def worst_success_margin(self, path_margin: float, max_episode_s: float) -> float:
        """The bound of the module docstring: how much a success's time, slip and limit terms may
        cost and still beat every other ending, progress + success_bonus - R_end."""
        best_end = self.progress * (1.0 + path_margin) - min(self.failure_penalty, self.time_cost_per_s * max_episode_s)
        return self.progress + self.success_bonus - best_end


@dataclass(frozen=True)
class TerminationConfig:
    """Thresholds of success and failure (see the module docstring); SI units."""

    success_slip_m: float = SLIP_LIMIT_M  # the same 1 mm as `waiter run`'s check (checks.py)
    failure_slip_m: float = 10e-3
    s_tol: float = 1e-3
    rest_p_dot: float = 1e-2
    rest_p_ddot: float = 1.0
    rest_qd_rad_s: float = 2e-2
    path_margin: float = 5e-3
    max_path_deviation_m: float = 0.05

    def __post_init__(self):
        _check_fields(self, positive=("success_slip_m", "failure_slip_m", "max_path_deviation_m"))


@dataclass(frozen=True)
class StepOutcome:
    """What one control step did, as the reward and termination need it."""

    s_old: float
    s_new: float
    slip_old_m: np.ndarray
    slip_new_m: np.ndarray
    qd_ratio: np.ndarray
    stick_ratio: np.ndarray
    saturated_fraction: float


def failure_reason(cfg: TerminationConfig, s: float, slip_m, fell, q, q_min, q_max,
                   path_deviation_m: float = 0.0) -> str | None:
    """The first failure that applies, as a short text, or None."""
    fell = np.asarray(fell).tolist()  # a handful of values: Python's own loops cost less than numpy's calls
    if True in fell:
        return f"cup {fell.index(True) + 1} fell off the tray"
    slip_m = np.asarray(slip_m).tolist()
    if slip_m and max(slip_m) > cfg.failure_slip_m:
        i = slip_m.index(max(slip_m))
        return f"cup {i + 1} slipped {slip_m[i] * 1e3:.1f} mm"
    for j, (x, lo, hi) in enumerate(zip(*(np.asarray(v, float).tolist() for v in (q, q_min, q_max)))):
        if x < lo or x > hi:
            return f"joint {j + 1} at {x:.3f} rad left its limits [{lo:.3f}, {hi:.3f}]"
    if not -cfg.path_margin <= s <= 1.0 + cfg.path_margin:
        return f"s = {s:.4f} left the path"
    if path_deviation_m > cfg.max_path_deviation_m:
        return f"the wrist is {path_deviation_m:.3f} m off the path"
    return None


def is_success(cfg: TerminationConfig, s: float, p_dot, p_ddot, qd, slip_m, legal: bool = True) -> bool:
    """s = 1 at rest with every cup within success_slip_m of its start, after a legal motion
    (``legal``: ``checks.motion_within_limits`` over the episode)."""
    slip_m = np.asarray(slip_m)
    return bool(legal and s >= 1.0 - cfg.s_tol and np.max(np.abs(p_dot)) <= cfg.rest_p_dot
                and np.max(np.abs(p_ddot)) <= cfg.rest_p_ddot and np.max(np.abs(qd)) <= cfg.rest_qd_rad_s
                and (slip_m.size == 0 or slip_m.max() <= cfg.success_slip_m))


def reward(cfg: RewardConfig, out: StepOutcome, control_dt_s: float, success: bool,
           failure: bool) -> tuple[float, dict]:
    """The step's reward and its terms (dict of floats, they sum to the reward)."""
    slip_new, slip_old = np.asarray(out.slip_new_m, float).tolist(), np.asarray(out.slip_old_m, float).tolist()
    d_slip = sum(_positive_part(new - old) for new, old in zip(slip_new, slip_old))
    excess = (sum(_positive_part(r - 1.0) for r in np.asarray(out.qd_ratio, float).tolist())
              + sum(_positive_part(r - 1.0) for r in np.asarray(out.stick_ratio, float).tolist())
              + out.saturated_fraction)
    terms = {"progress": float(cfg.progress * (out.s_new - out.s_old)),
             "time": float(-cfg.time_cost_per_s * control_dt_s),
             "slip": float(-cfg.slip_per_mm * d_slip / 1e-3),
             "limits": float(-cfg.limit * excess),
             "terminal": float(cfg.success_bonus * success - cfg.failure_penalty * failure)}
    return float(sum(terms.values())), terms


def _positive_part(x: float) -> float:
    """max(0, x) on a Python float, as np.maximum(0.0, x) gives it (NaN stays NaN)."""
    return 0.0 if x <= 0.0 else x
