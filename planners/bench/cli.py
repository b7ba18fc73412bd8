"""`waiter bench`: planner (nominal, robust, oracle, mpc) vs. TOPP-RA vs. RL vs. a naive motion."""
from __future__ import annotations

import argparse
from pathlib import Path

from waiter_env.options import add_scenario_option

from ..cluster.cli import add_ray_arguments

DESCRIPTION = """\
Run the time-optimal plan (nominal, robust over [uncertainty], the oracle told the true cups, and
mpc re-planning online from what it measures), the TOPP-RA level-tray baseline, the RL policies and
a slow level-tray motion on the same worlds. Families: paper (the paper's scenario); randomized (mu
+-15 % and cup positions +-10 mm that the planners are told, a random true robot, cup mass +-10 %);
uncertain (the cups' mu, mass, positions and fill drawn from the scenario's [uncertainty] and
hidden from every method but the oracle, a random true robot). Writes bench.csv, bench.md,
bench.json and bench.png to --out."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help="planner (nominal, robust, oracle, mpc) vs. TOPP-RA level tray vs. RL vs. a slow naive motion",
        description=DESCRIPTION,
        epilog="example: waiter bench --out logs/bench --episodes 20")
    p.add_argument("--out", type=Path, default=Path("logs/bench"), help="output folder (default logs/bench)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per method and scenario family (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the randomized scenarios (default 0)")
    p.add_argument("--policy", type=Path, default=None,
                   help="the rl and rl-reference methods' policy zip (default: the shipped from-scratch PPO on "
                        "WaiterPath-v0)")
    p.add_argument("--residual-policy", type=Path, default=None,
                   help="the rl-residual method's policy zip for every family (default: the shipped residual "
                        "PPO; on the uncertain family the one trained there)")
    add_scenario_option(p, "nominal scenario")
    p.add_argument("--families", default="paper,randomized",
                   help="comma-separated scenario families: paper, randomized, uncertain (default paper,randomized)")
    p.add_argument("--methods", default=None,
                   help="comma-separated subset of planner,planner-robust,oracle,mpc,toppra,rl,rl-reference,"
                        "rl-residual,rl-residual-reference,naive (default all)")
    add_ray_arguments(p, "each episode")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from .config import BenchConfig
    from .run import run_bench

    config = BenchConfig.from_cli(args.episodes, args.seed, args.policy, args.scenario, args.families,
                                  args.methods, residual_policy=args.residual_policy)
    if {"rl", "rl-residual"} & set(config.methods):
        from waiter_env.errors import MissingExtraError

        from ..rl.config import require_rl

        try:
            require_rl("the methods rl and rl-residual")
        except MissingExtraError as exc:
            others = ",".join(m for m in config.methods if m not in ("rl", "rl-residual")) or "planner"
            raise MissingExtraError(f"{exc}, or leave them out: --methods {others}") from None
    from ..cluster.cli import cluster_from_args, report_retries

    report = run_bench(config, args.out, cluster_from_args(args))
    report_retries(report.meta["executor"])
    print(report.markdown)
    print(f"wrote {', '.join(str(p) for p in report.files.values())}")
    return 0
