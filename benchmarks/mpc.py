"""Online re-planning against its period: ``planners.mpc`` at n = 30 / 50 / 100 / 250 on the paper scenario.

For each horizon it plays one MPC episode on the paper's world (true cups = nominal) and on the
same world with mu 20 % lower, and prints the re-plan time (p50, p99, max) against the period,
the late and failed re-plans, and the closed-loop t_e against the open-loop plan's. Exits 1 when the
default horizon misses a target of issue 27: p99 below the period, the nominal world's t_e within
2 % of the open-loop plan's, every cup within 1 mm. The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from planners.mpc import MpcConfig, MpcPolicy
from planners.ocp import OcpOptions, plan
from waiter_env.env.policies import PlannedTrajectoryPolicy
from waiter_env.env.waiter import WaiterEnv
from waiter_env.scenario import load_scenario


def play(world, policy, options=None) -> dict:
    env = WaiterEnv(world)
    try:
        obs, info = env.reset(seed=0, options=options)
        slip, done = 0.0, False
        while not done:
            obs, _, term, trunc, info = env.step(policy.act(obs))
            slip = max(slip, float(np.max(info["cup_slip_m"])))
            done = term or trunc
    finally:
        env.close()
    return {"success": bool(info["is_success"]), "t_e_s": float(info["t_s"]) if info["is_success"] else None,
            "max_slip_mm": 1e3 * slip}


def missed_targets(row: dict, name: str, open_loop_t_e: float) -> list[str]:
    """What the default horizon's episode on world ``name`` missed (empty: every target met)."""
    out = []
    if not row["solve_p99_s"] < row["period_s"]:
        out.append(f"{name}: re-plan p99 {1e3 * row['solve_p99_s']:.0f} ms is not below the period "
                   f"{1e3 * row['period_s']:.0f} ms")
    if not row["success"] or row["max_slip_mm"] > 1.0:
        out.append(f"{name}: the episode failed (max slip {row['max_slip_mm']:.2f} mm)")
    elif name == "nominal" and row["t_e_s"] > 1.02 * open_loop_t_e:
        out.append(f"nominal: t_e {row['t_e_s']:.3f} s is {row['t_e_s'] / open_loop_t_e:.3f}x the open-loop "
                   f"plan's {open_loop_t_e:.3f} s (target 1.02x)")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", default="30,50,100,250", help="shooting intervals to try (default 30,50,100,250)")
    parser.add_argument("--period-s", type=float, default=MpcConfig().period_s, help="re-plan period, s")
    args = parser.parse_args()
    nominal = load_scenario()
    worlds = {"nominal": nominal, "mu -20 %": nominal.with_cup_truth(mu=0.8 * nominal.cups.mu)}
    traj = plan(nominal, options=OcpOptions(progress=False, level_check=False))
    open_loop = PlannedTrajectoryPolicy(traj, 0.01, nominal)
    rows = {name: {"open_loop": play(w, open_loop, open_loop.reset_options())} for name, w in worlds.items()}
    print(f"period {args.period_s * 1e3:.0f} ms; open loop: " + ", ".join(
        f"{name} t_e {r['open_loop']['t_e_s'] or float('nan'):.3f} s, slip {r['open_loop']['max_slip_mm']:.2f} mm"
        for name, r in rows.items()))
    print("| n | world | re-plan p50 / p99 / max (ms) | late | failed | t_e (s) | t_e / open loop's | max slip (mm) |")
    print("|---|---|---|---|---|---|---|---|")
    for n in (int(v) for v in args.horizons.split(",")):
        policy = MpcPolicy(nominal, 0.01, MpcConfig(n_intervals=n, period_s=args.period_s))
        for name, world in worlds.items():
            r = play(world, policy)
            r.update(policy.replan_stats())
            rows[name][f"n={n}"] = r
            base = rows["nominal"]["open_loop"]["t_e_s"]
            t_e, ratio = ("-", "-") if r["t_e_s"] is None else (f"{r['t_e_s']:.3f}", f"{r['t_e_s'] / base:.3f}")
            print(f"| {n} | {name} | {1e3 * r['solve_p50_s']:.0f} / {1e3 * r['solve_p99_s']:.0f} / "
                  f"{1e3 * r['solve_max_s']:.0f} | {r['late']} of {r['replans']} | {r['failed']} | {t_e} | "
                  f"{ratio} | {r['max_slip_mm']:.2f} |", flush=True)
    default = f"n={MpcConfig().n_intervals}"
    failed = [line for name in worlds if default in rows[name]
              for line in missed_targets(rows[name][default], name, rows["nominal"]["open_loop"]["t_e_s"])]
    for line in failed:
        print(f"mpc: check failed: {line}", file=sys.stderr)
    print(json.dumps({"period_s": args.period_s, "worlds": rows, "ok": not failed}, default=float))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
