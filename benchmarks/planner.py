"""Planner speed on the paper's scenario, all in one process.

Prints one JSON object as its last line:
- cold_s: a cold solve: TOPP-RA initial guess, model build (symbolic model, derivatives, compiling
  the per-node C functions) and IPOPT;
- warm_s: a warm re-solve after mu changes by +5 %;
- toppra_s: TOPP-RA on the same path (level tray);
- t_e, t_e_warm, t_e_level (TOPP-RA level tray), iterations.
Targets (issue 4): cold_s <= 5 s and warm_s <= 1 s.
"""
from __future__ import annotations

import json
import time

from planners.ocp import OcpOptions, WaiterOcp
from planners.toppra_baseline import plan_level_tray
from waiter_env.scenario import load_scenario


def main() -> None:
    scenario = load_scenario()
    model = scenario.robot_model()
    start = time.perf_counter()
    baseline = plan_level_tray(scenario, model)
    toppra_s = time.perf_counter() - start
    ocp = WaiterOcp(scenario, model, OcpOptions())
    build_s = time.perf_counter() - start - toppra_s
    cold = ocp.solve(None, ocp.initial_guess(baseline))
    cold_s = time.perf_counter() - start
    start = time.perf_counter()
    warm = ocp.resolve(scenario.cups.mu * 1.05)
    warm_s = time.perf_counter() - start
    start = time.perf_counter()
    again = plan_level_tray(scenario, model)
    toppra_again_s = time.perf_counter() - start
    print(json.dumps({"cold_s": round(cold_s, 3), "warm_s": round(warm_s, 3),
                      "toppra_s": round(min(toppra_s, toppra_again_s), 3), "build_s": round(build_s, 3),
                      "compiled": ocp.nlp.compiled, "t_e": round(cold.t_e, 5), "t_e_warm": round(warm.t_e, 5),
                      "t_e_level": round(again.t_e, 5), "iterations": cold.iterations,
                      "warm_iterations": warm.iterations, "status": cold.status, "warm_status": warm.status}))


if __name__ == "__main__":
    main()
