"""Identification speed: the pieces that set the wall time of ``waiter identify``.

Prints one JSON object as its last line:
- objective_ms: log cond of the information matrix with its analytic gradient (250 grid times);
- log_cond_ms: log cond alone, what SLSQP's per-iteration callback reads;
- fd_gradient_ms: the same gradient by forward differences (what SLSQP would do without it);
- constraints_ms: all excitation constraints with their Jacobian (limits, torque, clearance);
- clearance_us: one f(q) (eq. 9) from pybullet.getClosestPoints;
- plant_steps_per_s, plant_rtf: the measurement loop (PD + feed-forward) on the plant;
- fit_ms: processing plus weighted least squares of one measured period.
"""
from __future__ import annotations

import json
import time

from planners.identification.base_parameters import find_base_parameters
from planners.identification.clearance import Clearance
from planners.identification.excitation import (ConditionObjective, ExcitationConfig, ExcitationConstraints,
                                                ExcitationLimits, seeded_start)
from planners.identification.measurement import MeasurementConfig, process, run_on_plant
from planners.identification.pipeline import fit
from waiter_env.scenario import load_scenario


def best_of(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    scenario = load_scenario()
    model = scenario.robot_model()
    config = ExcitationConfig()
    base = find_base_parameters(model)
    limits = ExcitationLimits.from_scenario(scenario, model, config)
    with Clearance(scenario) as clearance:
        traj = seeded_start(model, clearance, limits, config, seed=0)
        x = traj.coefficients.ravel()
        obj = ConditionObjective(model, base, scenario.limits.tau_max_nm, config.w0_rad_s,
                                 config.n_harmonics, config.n_objective)
        cons = ExcitationConstraints(model, clearance, limits, config, config.grid_margin)

        def fd_gradient():
            obj.value_and_grad(x)
            for i in range(x.size):
                dx = x.copy()
                dx[i] += 1e-7
                obj.value_and_grad(dx)

        def constraints():
            cons._cache.clear()
            cons.inequality(x)
            cons.inequality_jac(x)

        objective_s = best_of(lambda: obj.value_and_grad(x))
        log_cond_s = best_of(lambda: obj.log_cond(x))
        fd_s = best_of(fd_gradient, 1)
        constraints_s = best_of(constraints, 3)
        clearance_s = best_of(lambda: clearance.distance(x[::11]), 50)
    mconf = MeasurementConfig(n_periods=1.0)
    t = time.perf_counter()
    raw = run_on_plant(scenario, traj, mconf, seed=0, progress=False)
    sim_s = time.perf_counter() - t
    fit_s = best_of(lambda: fit(model, base, process(raw, mconf), scenario.limits.tau_max_nm), 3)
    print(json.dumps({
        "objective_ms": 1e3 * objective_s, "log_cond_ms": 1e3 * log_cond_s, "fd_gradient_ms": 1e3 * fd_s,
        "gradient_speedup": fd_s / objective_s, "constraints_ms": 1e3 * constraints_s,
        "clearance_us": 1e6 * clearance_s, "plant_steps_per_s": len(raw.t_s) / sim_s,
        "plant_rtf": len(raw.t_s) * raw.dt_s / sim_s, "fit_ms": 1e3 * fit_s}))


if __name__ == "__main__":
    main()
