"""The command line's side: ``--ray`` and ``--ray-cpus``, ``waiter train --seeds``, retries."""
from __future__ import annotations

import argparse
import sys

from .session import ClusterConfig, ClusterError, check_reachable, require_ray
from .training import grid_configs, parse_seeds, summary_markdown, train_seeds


def add_ray_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """--ray [ADDRESS] and --ray-cpus (needs the [cluster] extra)."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help=f"{what} as Ray tasks: on the cluster whose head is ADDRESS (HOST:PORT, from `ray start "
                        "--head`), or without ADDRESS on a local Ray with the machine's CPUs (pip install "
                        "\"waiter[cluster]\")")
    p.add_argument("--ray-cpus", type=int, default=None, metavar="N", help="CPUs of the local Ray (default: all)")


def cluster_from_args(args) -> ClusterConfig | None:
    """``--ray [ADDRESS]`` and ``--ray-cpus N`` as a ClusterConfig (None without --ray)."""
    if getattr(args, "ray", None) is None:
        if getattr(args, "ray_cpus", None) is not None:
            raise ClusterError("--ray-cpus sizes a local Ray: add --ray")
        return None
    if args.ray != "local" and args.ray_cpus is not None:
        raise ClusterError(f"--ray-cpus sizes a local Ray; the cluster at {args.ray} has the CPUs its nodes gave it")
    cluster = ClusterConfig(address=None if args.ray == "local" else args.ray, num_cpus=args.ray_cpus)
    require_ray("--ray")  # fail before any work, as ray_session would after it
    if cluster.address is not None:
        check_reachable(cluster.address, cluster.connect_timeout_s)
    return cluster


def cmd_train_many(args, train_config) -> int:
    """`waiter train --seeds ... [--ray [ADDRESS]] [--grid FILE]`."""
    from ..rl import require_rl

    require_rl("training")
    seeds = parse_seeds(args.seeds) if args.seeds else (train_config(args).seed,)
    if args.grid is not None:
        if args.hyperparams is not None:
            raise ClusterError("--grid and --hyperparams both name the hyperparameters: give one")
        overrides = {"algo": args.algo, "total_steps": args.steps, "n_envs": args.envs,
                     "failure_penalty": args.failure_penalty, "scenario": str(args.scenario),
                     "checkpoint_every": args.checkpoint_every, "eval_every": args.eval_every,
                     "eval_episodes": args.eval_episodes}
        configs = grid_configs(args.grid, **overrides)
    else:
        configs = {"": train_config(args)}
    if args.grid is not None and args.ray is None:  # Tune on a local Ray
        cluster = ClusterConfig(num_cpus=args.ray_cpus)
    else:
        cluster = cluster_from_args(args)
    if cluster is not None:
        if args.pin_workers:
            raise ClusterError("--pin-workers cannot be used on Ray: its trainings share the machine's CPUs")
        require_ray("waiter train --grid" if args.grid is not None else "waiter train --ray",
                    tune=args.grid is not None)
    summary = train_seeds(configs, seeds, args.out, cluster, tune=args.grid is not None)
    for line in summary_markdown(summary).splitlines():
        print(line)
    print(f"wrote {summary['files']['json']}, {summary['files']['md']} and one folder per run under {args.out}")
    return 0


def report_retries(executor: dict, stream=sys.stderr) -> None:
    """One stderr line per episode or run that ran again after its worker died (the CLI calls this)."""
    for name in executor.get("retried", []):
        print(f"warning: {name} was run again after its Ray worker died", file=stream)
