"""What robustness costs and buys: ``waiter bench --families uncertain`` for the planning methods.

Runs the nominal plan (open loop), the robust plan, the oracle (told the cups' true world) and
TOPP-RA at the lowest mu on the same hidden worlds (``planners.bench``, family ``uncertain``) and
prints the ratios: each method's success rate and mean t_e over the oracle's, and on the worlds
where both succeed, the median of the paired ratios. First it times how fast ``plan(...,
robust=True)`` refuses two ranges too wide for any motion (the heaviest cups, the lowest mu).
Exits 1 when the robust plan misses its targets (success >= 97 %, mean t_e <= 1.10x the
oracle's, a refusal within 5 s). The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

import numpy as np

from planners.bench import BenchConfig, run_bench
from planners.ocp import OcpOptions, PlanningError, plan
from waiter_env.scenario import load_scenario

METHODS = ("planner", "planner-robust", "oracle", "toppra")
SUCCESS_TARGET, T_E_TARGET, REFUSAL_TARGET_S = 0.97, 1.10, 5.0
TOO_WIDE = {"cup_mass_factor": [0.7, 100.0], "mu": [0.0005, 0.4]}


def refusal_times() -> dict:
    """Seconds ``plan(..., robust=True)`` takes to refuse each range of TOO_WIDE, with its message."""
    nominal = load_scenario()
    out = {}
    for key, bounds in TOO_WIDE.items():
        ranges = {**nominal.to_dict()["uncertainty"], key: bounds}
        start = time.perf_counter()
        try:
            plan(nominal.replace(uncertainty=ranges), options=OcpOptions(progress=False), robust=True)
            message = None
        except PlanningError as exc:
            message = str(exc)
        out[key] = {"s": time.perf_counter() - start, "message": message}
        print(f"refused {key} = {bounds} in {out[key]['s']:.2f} s: {message}")
    return out


def paired_ratio(episodes: list, method: str, reference: str = "oracle") -> float:
    """Median of t_e(method) / t_e(reference) over the worlds where both succeeded."""
    by = {(e.method, e.index): e for e in episodes}
    ratios = [by[(method, i)].t_e_s / by[(reference, i)].t_e_s for (m, i) in by
              if m == method and by[(m, i)].success and by.get((reference, i)) and by[(reference, i)].success]
    return float(np.median(ratios)) if ratios else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40, help="worlds (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="the bench's seed (default 0)")
    parser.add_argument("--out", default=None, help="bench output folder (default: a temporary one)")
    args = parser.parse_args()
    refusals = refusal_times()
    config = BenchConfig(episodes=args.episodes, seed=args.seed, families=("uncertain",), methods=METHODS)
    with tempfile.TemporaryDirectory(prefix="waiter_uncertainty_") as tmp:
        report = run_bench(config, args.out or tmp)
    rows = {r["method"]: r for r in report.rows}
    oracle_t_e = rows["oracle"]["t_e_mean_s"]
    figures = {}
    print("| method | success | mean t_e (s) | mean t_e / oracle's | paired median / oracle | max slip (mm) |")
    print("|---|---|---|---|---|---|")
    for m in METHODS:
        r = rows[m]
        figures[m] = {"success_rate": r["success_rate"], "t_e_mean_s": r["t_e_mean_s"],
                      "t_e_over_oracle": r["t_e_mean_s"] / oracle_t_e,
                      "paired_over_oracle": paired_ratio(report.episodes, m), "max_slip_mm": r["max_slip_mm"]}
        f = figures[m]
        print(f"| {m} | {f['success_rate']:.0%} | {f['t_e_mean_s']:.3f} | {f['t_e_over_oracle']:.3f} | "
              f"{f['paired_over_oracle']:.3f} | {f['max_slip_mm']:.2f} |")
    robust = figures["planner-robust"]
    failed = [f"planner-robust succeeds in {robust['success_rate']:.0%} of the worlds (target {SUCCESS_TARGET:.0%})"
              ] if not robust["success_rate"] >= SUCCESS_TARGET else []
    if not robust["t_e_over_oracle"] <= T_E_TARGET:
        failed.append(f"planner-robust's mean t_e is {robust['t_e_over_oracle']:.3f}x the oracle's "
                      f"(target {T_E_TARGET:.2f}x)")
    failed += [f"the range {k} was refused in {r['s']:.2f} s (target {REFUSAL_TARGET_S:g} s)" if r["message"]
               else f"the range {k} was not refused" for k, r in refusals.items()
               if not (r["message"] and r["s"] <= REFUSAL_TARGET_S)]
    for line in failed:
        print(f"uncertainty: check failed: {line}", file=sys.stderr)
    print(json.dumps({"episodes": args.episodes, "seed": args.seed, "wall_s": report.meta["wall_s"],
                      "methods": figures, "refusals": refusals, "ok": not failed}, default=float))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
