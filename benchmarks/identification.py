"""Identification speed: the pieces that set the wall time of ``waiter identify``.

Prints one JSON object as its last line:
- objective_ms: log cond of the information matrix with its analytic gradient (250 grid times);
- log_cond_ms: log cond alone, what SLSQP's per-iteration callback reads;
- fd_gradient_ms: the same gradient by forward differences (what SLSQP would do without it);
- constraints_ms: all excitation constraints with their Jacobian (limits, torque, clearance);
- clearance_us: one f(q) (eq. 9) from pybullet.getClosestPoints;
- plant_steps_per_s, plant_rtf: the measurement loop (PD + feed-forward) on the plant;
- fit_ms: processing plus weighted least squares of one measured period;
- excitation_s: time to the excitation ``waiter identify`` uses (the stored one when its key
  matches, ``excitation_store``), with excitation_source saying which;
- excitation_optimize_s: a fresh SLSQP optimization, about 1.5 minutes here: null unless run with
  ``--optimize``;
- identify_s: the whole ``waiter identify --quiet`` as a user runs it (``waiter_cli.main``);
- load_average_1min, cpu_count: the machine's load, which moves every figure above.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# this script is in benchmarks/, whose hil.py would shadow the hil package that waiter_cli loads
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import waiter_cli  # noqa: E402
from planners.identification.base_parameters import find_base_parameters  # noqa: E402
from planners.identification.clearance import Clearance  # noqa: E402
from planners.identification.excitation import (ConditionObjective, ExcitationConfig,  # noqa: E402
                                                ExcitationConstraints, ExcitationLimits, optimize_excitation,
                                                seeded_start)
from planners.identification.excitation.store import excitation_for  # noqa: E402
from planners.identification.measurement import MeasurementConfig, process, run_on_plant  # noqa: E402
from planners.identification.pipeline import fit  # noqa: E402
from waiter_env.scenario import load_scenario  # noqa: E402


def best_of(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--optimize", action="store_true", help="also time a fresh excitation optimization")
    args = parser.parse_args()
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
        t = time.perf_counter()
        used = excitation_for(model, base, clearance, limits, scenario.limits.tau_max_nm, config, 0, progress=False)
        excitation_s = time.perf_counter() - t
        optimize_s = None
        if args.optimize:
            t = time.perf_counter()
            optimize_excitation(model, base, clearance, limits, scenario.limits.tau_max_nm, config, 0, progress=False)
            optimize_s = time.perf_counter() - t
    mconf = MeasurementConfig(n_periods=1.0)
    t = time.perf_counter()
    raw = run_on_plant(scenario, traj, mconf, seed=0, progress=False)
    sim_s = time.perf_counter() - t
    fit_s = best_of(lambda: fit(model, base, process(raw, mconf), scenario.limits.tau_max_nm), 3)
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        code = waiter_cli.main(["identify", "--out", out, "--quiet"])
        identify_s = time.perf_counter() - t
    if code:
        raise SystemExit(f"waiter identify exited with {code}")
    print(f"excitation {used.source['kind']} in {1e3 * excitation_s:.1f} ms; waiter identify {identify_s:.1f} s")
    print(json.dumps({
        "objective_ms": 1e3 * objective_s, "log_cond_ms": 1e3 * log_cond_s, "fd_gradient_ms": 1e3 * fd_s,
        "gradient_speedup": fd_s / objective_s, "constraints_ms": 1e3 * constraints_s,
        "clearance_us": 1e6 * clearance_s, "plant_steps_per_s": len(raw.t_s) / sim_s,
        "plant_rtf": len(raw.t_s) * raw.dt_s / sim_s, "fit_ms": 1e3 * fit_s,
        "excitation_s": round(excitation_s, 4), "excitation_source": used.source["kind"],
        "excitation_optimize_s": None if optimize_s is None else round(optimize_s, 1),
        "identify_s": round(identify_s, 1), "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count()}))


if __name__ == "__main__":
    main()
