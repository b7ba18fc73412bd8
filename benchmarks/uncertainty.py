"""What robustness costs and buys: ``waiter bench --families uncertain`` for the planning methods.

Runs the nominal plan (open loop), the robust plan, the oracle (told the cups' true world) and
TOPP-RA at the lowest mu on the same hidden worlds (``planners.bench``, family ``uncertain``) and
prints the ratios: each method's success rate and mean t_e over the oracle's, and on the worlds
where both succeed, the median of the paired ratios. Exits 1 when the robust plan misses its
targets (success >= 97 %, mean t_e <= 1.10x the oracle's). The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile

import numpy as np

from planners.bench import BenchConfig, run_bench

METHODS = ("planner", "planner-robust", "oracle", "toppra")
SUCCESS_TARGET, T_E_TARGET = 0.97, 1.10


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
    for line in failed:
        print(f"uncertainty: check failed: {line}", file=sys.stderr)
    print(json.dumps({"episodes": args.episodes, "seed": args.seed, "wall_s": report.meta["wall_s"],
                      "methods": figures, "ok": not failed}, default=float))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
