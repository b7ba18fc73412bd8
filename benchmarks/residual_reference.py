"""What the residual policy's reference does alone: ``waiter bench``'s ``rl-residual-reference`` row.

That row plays the residual controller with the action held at zero (the reference: TOPP-RA's
timing, 10 % faster after the start, with the tilt rule; ``planners.rl.residual.ReferenceAction``)
on the bench's worlds and seed, so the trained policy's row can be read against it. This script
runs that row alone and prints the per-family rows as markdown, then one JSON object as its last
line (the same as ``waiter bench --methods rl-residual-reference``).
"""
from __future__ import annotations

import argparse
import json
import tempfile

from planners.bench import BenchConfig, run_bench
from planners.rl.residual import ResidualConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per family (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="the bench's seed (default 0)")
    parser.add_argument("--families", default="paper,randomized", help="comma-separated (default paper,randomized)")
    args = parser.parse_args()
    config = BenchConfig(episodes=args.episodes, seed=args.seed, families=tuple(args.families.split(",")),
                         methods=("rl-residual-reference",), progress=False)
    with tempfile.TemporaryDirectory(prefix="waiter_reference_") as out:
        rows = run_bench(config, out).family_rows
    for r in rows:
        print(f"| {r['family']} | {r['success_rate']:.0%} | {r['t_e_mean_s']:.3f} | {r['max_slip_mm']:.2f} |")
    print(json.dumps({"config": ResidualConfig().__dict__ | {"boost_s": list(ResidualConfig().boost_s)},
                      "rows": rows}, default=float))


if __name__ == "__main__":
    main()
