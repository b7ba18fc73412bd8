"""`waiter train` (PPO/SAC on WaiterEnv) and `waiter bench` (planner vs. baselines vs. RL)."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from waiter_env.scenario import PAPER_SCENARIO


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train the residual (default) or from-scratch RL policy on WaiterEnv",
        description="Train stable-baselines3 PPO on WaiterEnv: residual RL on the TOPP-RA level-tray "
                    "motion (--method residual, the default: the agent learns the tray tilt and the timing) "
                    "or from scratch on the env's jerk action (--method scratch, PPO or SAC). SubprocVecEnv "
                    "workers (forkserver), seeded; SB3's Monitor, EvalCallback and CheckpointCallback; writes "
                    "the policy zip and its JSON sidecar, best_model.zip, checkpoints, curve.png and "
                    "train.json to --out, all atomically. --hyperparams reads an RL Baselines3 Zoo YAML; "
                    "--steps, --envs, --seed given on the command line override it.",
        epilog="example (the shipped residual policy): waiter train --hyperparams "
               "planners/assets/residual_ppo.yml --seed 0 --out logs/train_residual")
    p.add_argument("--method", choices=("residual", "scratch"), default=None,
                   help="residual (default) or scratch; with --hyperparams the YAML's env id decides")
    p.add_argument("--algo", choices=("ppo", "sac"), default=None, help="algorithm (default ppo; sac: scratch only)")
    p.add_argument("--hyperparams", type=Path, default=None, metavar="FILE",
                   help="RL Baselines3 Zoo YAML (planners/assets/residual_ppo.yml, scratch_ppo.yml)")
    p.add_argument("--steps", type=int, default=None, help="environment steps in total (default 150000)")
    p.add_argument("--envs", type=int, default=None, help="SubprocVecEnv workers (default 2)")
    p.add_argument("--seed", type=int, default=None, help="seed of the policy and the envs (default 0)")
    p.add_argument("--scenario", default=str(PAPER_SCENARIO), help="scenario TOML (default: the paper's)")
    p.add_argument("--failure-penalty", type=float, default=None,
                   help="scratch: the training env's failure penalty (default 100; WaiterEnv's own is 10)")
    p.add_argument("--checkpoint-every", type=int, default=25_000, help="steps between checkpoints (0: none)")
    p.add_argument("--eval-every", type=int, default=50_000,
                   help="steps between EvalCallback evaluations (0: none; default 50000)")
    p.add_argument("--eval-episodes", type=int, default=6, help="episodes per evaluation (default 6)")
    p.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                   help="SB3's TensorBoard log into DIR (needs tensorboard installed)")
    p.add_argument("--pin-workers", action="store_true",
                   help="pin worker i to CPU i (Linux), for a machine the training has to itself; not with --ray")
    p.add_argument("--out", type=Path, default=Path("logs/train"), help="output folder (default logs/train)")
    p.add_argument("--seeds", default=None, metavar="LIST",
                   help="train once per seed, e.g. 0,1,2: seed_N/ per run and train_summary.json/.md (mean ± std)")
    p.add_argument("--grid", type=Path, default=None, metavar="FILE",
                   help="a --hyperparams YAML whose values may be {grid_search: [...]}: one Ray Tune trial per "
                        "grid point and seed")
    _ray_arguments(p, "the seeds")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "bench", help="planner (nominal, robust, oracle) vs. TOPP-RA level tray vs. RL vs. a slow naive motion",
        description="Run the time-optimal plan (nominal, robust over [uncertainty], and the oracle told the true "
                    "cups), the TOPP-RA level-tray baseline, the RL policies and a slow level-tray motion on the "
                    "same worlds. Families: paper (the paper's scenario); randomized (mu +-15 % and cup positions "
                    "+-10 mm that the planners are told, a random true robot, cup mass +-10 %); uncertain (the "
                    "cups' mu, mass, positions and fill drawn from the scenario's [uncertainty] and hidden from "
                    "every method but the oracle, a random true robot). Writes bench.csv, bench.md, bench.json "
                    "and bench.png to --out.",
        epilog="example: waiter bench --out logs/bench --episodes 20")
    p.add_argument("--out", type=Path, default=Path("logs/bench"), help="output folder (default logs/bench)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per method and scenario family (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the randomized scenarios (default 0)")
    p.add_argument("--policy", type=Path, default=None,
                   help="the rl method's policy zip (default: the shipped from-scratch PPO)")
    p.add_argument("--residual-policy", type=Path, default=None,
                   help="the rl-residual method's policy zip (default: the shipped residual PPO)")
    p.add_argument("--scenario", default=str(PAPER_SCENARIO), help="nominal scenario TOML (default: the paper's)")
    p.add_argument("--families", default="paper,randomized",
                   help="comma-separated scenario families: paper, randomized, uncertain (default paper,randomized)")
    p.add_argument("--methods", default=None,
                   help="comma-separated subset of planner,planner-robust,oracle,mpc,toppra,rl,rl-residual,"
                        "naive (default all)")
    _ray_arguments(p, "each episode")
    p.set_defaults(func=cmd_bench)


def _ray_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """--ray [ADDRESS] and --ray-cpus (planners.cluster; needs the [cluster] extra)."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help=f"{what} as Ray tasks: on the cluster whose head is ADDRESS (HOST:PORT, from `ray start "
                        "--head`), or without ADDRESS on a local Ray with the machine's CPUs (pip install "
                        "\"waiter[cluster]\")")
    p.add_argument("--ray-cpus", type=int, default=None, metavar="N", help="CPUs of the local Ray (default: all)")


def train_config(args):
    """The TrainConfig of ``waiter train``'s arguments (YAML first, then the flags given)."""
    from .rl import TrainConfig, config_from_hyperparams

    flags = {"method": args.method, "algo": args.algo, "total_steps": args.steps, "n_envs": args.envs,
             "seed": args.seed, "failure_penalty": args.failure_penalty}
    common = {"scenario": str(args.scenario), "checkpoint_every": args.checkpoint_every,
              "eval_every": args.eval_every, "eval_episodes": args.eval_episodes,
              "tensorboard": None if args.tensorboard is None else str(args.tensorboard),
              "pin_workers": args.pin_workers}
    if args.hyperparams is not None:
        config = config_from_hyperparams(args.hyperparams, **{k: v for k, v in flags.items() if k != "method"},
                                         **common)
        if args.method is not None and args.method != config.method:
            from .rl import TrainingError
            raise TrainingError(f"--method {args.method} contradicts {args.hyperparams} (a {config.method} env id)")
        return config
    return TrainConfig(**{k: v for k, v in flags.items() if v is not None}, **common)


def cmd_train(args) -> int:
    from .rl import require_rl, train

    if args.seeds or args.grid or args.ray:
        from .cluster import cmd_train_many
        return cmd_train_many(args, train_config)
    require_rl("training")
    config = train_config(args)
    result = train(config, args.out)
    tail = result.episode_returns[-20:]
    mean = f"{tail.mean():.2f}" if len(tail) else "n/a"
    print(f"trained {config.method} {config.algo.upper()} for {result.model.num_timesteps} steps in "
          f"{result.wall_s:.0f} s ({result.steps_per_s:.0f} steps/s, {config.n_envs} "
          f"worker{'s' if config.n_envs != 1 else ''}); "
          f"{len(result.episode_returns)} episodes, mean return of the last 20: {mean}")
    t_e = f"mean t_e {result.t_e_mean_s:.3f} s" if math.isfinite(result.t_e_mean_s) else "no episode succeeded"
    print(f"final evaluation ({config.eval_episodes} episode{'s' if config.eval_episodes != 1 else ''}): "
          f"success {result.success_rate:.0%}, {t_e}")
    print(f"policy: {result.files['policy']}  curve: {result.files['curve']}")
    return 0


def cmd_bench(args) -> int:
    from .bench import BenchConfig, run_bench

    config = BenchConfig.from_cli(args.episodes, args.seed, args.policy, args.scenario, args.families,
                                  args.methods, residual_policy=args.residual_policy)
    if {"rl", "rl-residual"} & set(config.methods):
        from waiter_env.errors import MissingExtraError

        from .rl import require_rl

        try:
            require_rl("the methods rl and rl-residual")
        except MissingExtraError as exc:
            others = ",".join(m for m in config.methods if not m.startswith("rl")) or "planner"
            raise MissingExtraError(f"{exc}, or leave them out: --methods {others}") from None
    from .cluster import cluster_from_args, report_retries

    report = run_bench(config, args.out, cluster_from_args(args))
    report_retries(report.meta["executor"])
    print(report.markdown)
    print(f"wrote {', '.join(str(p) for p in report.files.values())}")
    return 0
