"""Planner speed on the paper's scenario, all in one process.

Prints one JSON object as its last line:
- cold_s: a cold solve: TOPP-RA initial guess, model build (symbolic model, derivatives, compiling
  the per-node C functions) and IPOPT;
- warm_s: a warm re-solve after mu changes by +5 %;
- toppra_s: TOPP-RA on the same path (level tray);
- t_e, t_e_warm, t_e_level (TOPP-RA level tray), iterations;
- infeasible_s: ``plan`` refusing a torque limit that holds the arm at the start but not halfway
  (joint 2's tau_max 530 N m: 472 N m needed at s = 0, 494 at s = 0.5 against 477 allowed);
- cli_s: one ``waiter plan`` with default options (plots, level-tray check) in a subprocess, imports
  included; cli_over_cold = cli_s / cold_s.
Targets: cold_s <= 5 s and warm_s <= 1 s (issue 4); infeasible_s <= 5 s and cli_over_cold <= 2
(issue 13).
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time

from planners.ocp import OcpOptions, PlanningError, WaiterOcp, plan
from planners.toppra_baseline import plan_level_tray
from waiter_env.scenario import load_scenario

HALFWAY_INFEASIBLE_TAU_MAX_NM = [1126.0, 530.0, 849.0, 264.0, 615.0, 189.0]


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
    infeasible_s = time_to_refuse(scenario.replace(limits__tau_max_nm=HALFWAY_INFEASIBLE_TAU_MAX_NM))
    cli_s = time_cli_plan()
    print(json.dumps({"cold_s": round(cold_s, 3), "warm_s": round(warm_s, 3),
                      "infeasible_s": round(infeasible_s, 3), "cli_s": round(cli_s, 3),
                      "cli_over_cold": round(cli_s / cold_s, 2),
                      "toppra_s": round(min(toppra_s, toppra_again_s), 3), "build_s": round(build_s, 3),
                      "compiled": ocp.nlp.compiled, "t_e": round(cold.t_e, 5), "t_e_warm": round(warm.t_e, 5),
                      "t_e_level": round(again.t_e, 5), "iterations": cold.iterations,
                      "warm_iterations": warm.iterations, "status": cold.status, "warm_status": warm.status}))


def time_to_refuse(scenario) -> float:
    """Seconds until ``plan`` raises PlanningError for an infeasible scenario."""
    start = time.perf_counter()
    try:
        plan(scenario, options=OcpOptions(progress=False))
    except PlanningError as exc:
        print(f"refused: {exc}", file=sys.stderr)
        return time.perf_counter() - start
    raise SystemExit("the halfway-infeasible scenario was planned: the benchmark's case is stale")


def time_cli_plan() -> float:
    """Seconds of one ``waiter plan`` with default options, in a fresh interpreter."""
    with tempfile.TemporaryDirectory(prefix="waiter_bench_") as out:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "waiter_cli", "plan", "--out", out], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - start


if __name__ == "__main__":
    main()
