"""The naive method: a level tray on a smooth cruise, as slow as it must be to keep every cup
well inside its friction cone (found by stepping its duration up)."""
from __future__ import annotations

import numpy as np

from waiter_env.scenario import Scenario

from .config import BenchConfig, BenchError


def smooth_cruise(T: float, ramp_fraction: float = 0.25):
    """s(t) on [0, T]: constant speed with jerk-continuous ramps (acceleration 1 - cos) of
    ramp_fraction * T at both ends, from rest at s = 0 to rest at s = 1."""
    Tr = ramp_fraction * T
    v = 1.0 / (T - Tr)

    def up(t):  # the ramp from rest: s, sd, sdd at 0 <= t <= Tr
        w = 2 * np.pi / Tr
        sdd = v / Tr * (1 - np.cos(w * t))
        sd = v / Tr * (t - np.sin(w * t) / w)
        s = v / Tr * (t * t / 2 + (np.cos(w * t) - 1) / (w * w))
        return s, sd, sdd

    def sample(t):
        t = np.clip(np.asarray(t, float), 0.0, T)
        s1, sd1, sdd1 = up(np.minimum(t, Tr))
        s3, sd3, sdd3 = up(np.minimum(T - t, Tr))
        cruise = (t > Tr) & (t < T - Tr)
        s = np.where(t <= Tr, s1, np.where(cruise, v * Tr / 2 + v * (t - Tr), 1.0 - s3))
        sd = np.where(t <= Tr, sd1, np.where(cruise, v, sd3))
        sdd = np.where(t <= Tr, sdd1, np.where(cruise, 0.0, -sdd3))
        return s, sd, sdd

    return sample


def naive_duration(scenario: Scenario, model, level_path, config: BenchConfig, step_s: float = 0.25,
                   t_max_s: float = 9.0) -> tuple[float, dict]:
    """The shortest T (multiple of step_s) whose smooth cruise keeps every cup's stick ratio at
    mu x (1 - mu_spread) and every velocity and torque ratio below the naive margins."""
    lim = scenario.limits
    mu_low = scenario.cups.mu * (1 - config.mu_spread)
    for T in np.arange(1.0, t_max_s + 1e-9, step_s):
        t = np.linspace(0.0, T, 801)
        q, qd, qdd = level_path.joint_motion(*smooth_cruise(T)(t))
        f = np.array([model.cup_specific_forces(*k) for k in zip(q, qd, qdd)])
        stick = float(scenario.cups.stick_ratios(f, mu_low).max())
        qd_ratio = float((np.abs(qd) / np.asarray(lim.qd_max_rad_s)).max())
        tau = model.inverse_dynamics(q, qd, qdd)
        tau_ratio = float((np.abs(tau) / np.asarray(lim.tau_max_nm)).max())
        if stick <= config.naive_stick_ratio and max(qd_ratio, tau_ratio) <= config.naive_limit_ratio:
            return float(T), {"stick_ratio_at_mu_low": stick, "qd_ratio": qd_ratio, "tau_ratio": tau_ratio}
    raise BenchError(f"no naive duration up to {t_max_s} s keeps the stick ratio below {config.naive_stick_ratio}")


