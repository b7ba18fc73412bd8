"""What the residual policy's reference does alone: ``waiter bench``'s rl-residual row with zero action.

Plays the residual controller with the action held at zero (the reference: TOPP-RA's timing,
10 % faster after the start, with the tilt rule) on the bench's worlds and seed, the way the
bench plays rl-residual (``planners.bench.run_episode_spec``), so the trained policy's row can be
read against it. Prints the per-family rows as markdown and one JSON object as its last line.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from planners import bench
from planners.rl.residual import ResidualConfig
from waiter_env.scenario import load_scenario


class ZeroModel:
    """Stands in for the SB3 model: predict() gives the zero residual action."""

    def predict(self, obs, deterministic=True):
        return np.zeros(3, np.float32), None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per family (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="the bench's seed (default 0)")
    args = parser.parse_args()
    config = bench.BenchConfig(episodes=args.episodes, seed=args.seed, methods=("rl-residual",), progress=False)
    nominal = load_scenario(config.scenario)
    methods = bench.worker_methods(config, nominal)
    methods._models["rl-residual"] = ZeroModel()  # the same policy wrapper, the action held at zero
    rows = []
    for family in config.families:
        eps = [bench.run_episode_spec(config, nominal, v, "rl-residual")
               for v in bench.draw_variants(config, nominal) if v.family == family]
        rows.append(bench.aggregate(eps, "reference alone (zero action)", family))
    for r in rows:
        print(f"| {r['family']} | {r['success_rate']:.0%} | {r['t_e_mean_s']:.3f} | {r['max_slip_mm']:.2f} |")
    print(json.dumps({"config": ResidualConfig().__dict__ | {"boost_s": list(ResidualConfig().boost_s)},
                      "rows": rows}, default=float))


if __name__ == "__main__":
    main()
