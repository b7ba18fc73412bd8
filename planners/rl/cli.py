"""`waiter train`: PPO/SAC on WaiterEnv, one seed here or several as Ray tasks."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from waiter_env.options import add_scenario_option

from ..cluster.cli import add_ray_arguments

DESCRIPTION = """\
Train stable-baselines3 PPO on WaiterEnv: residual RL on the TOPP-RA level-tray motion (--method
residual, the default: the agent learns the tray tilt and the timing), from scratch on the path
(--method path, WaiterPath-v0: the agent sets the path's clock rate and the tray's lean) or from
scratch on the env's jerk action (--method scratch, PPO or SAC). SubprocVecEnv workers (forkserver), seeded; SB3's
Monitor, EvalCallback and CheckpointCallback; writes the policy zip and its JSON sidecar,
best_model.zip, checkpoints, curve.png and train.json to --out, all atomically. --hyperparams reads
an RL Baselines3 Zoo YAML; --steps, --envs, --seed given on the command line override it."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train the residual (default) or from-scratch RL policy on WaiterEnv",
        description=DESCRIPTION,
        epilog="example (the shipped residual policy): waiter train --hyperparams "
               "planners/assets/residual_ppo.yml --seed 0 --out logs/train_residual")
    p.add_argument("--method", choices=("residual", "path", "scratch"), default=None,
                   help="residual (default), path (from scratch on WaiterPath-v0) or scratch (from scratch on "
                        "Waiter-v0's jerk action); with --hyperparams the YAML's env id decides")
    p.add_argument("--algo", choices=("ppo", "sac"), default=None, help="algorithm (default ppo; sac: scratch only)")
    p.add_argument("--hyperparams", type=Path, default=None, metavar="FILE",
                   help="RL Baselines3 Zoo YAML (planners/assets/residual_ppo.yml, path_ppo.yml, scratch_ppo.yml)")
    p.add_argument("--steps", type=int, default=None, help="environment steps in total (default 150000)")
    p.add_argument("--envs", type=int, default=None, help="SubprocVecEnv workers (default 2)")
    p.add_argument("--seed", type=int, default=None, help="seed of the policy and the envs (default 0)")
    add_scenario_option(p)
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
    add_ray_arguments(p, "the seeds")
    p.set_defaults(func=cmd_train)


def train_config(args):
    """The TrainConfig of ``waiter train``'s arguments (YAML first, then the flags given)."""
    from .config import TrainConfig, config_from_hyperparams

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
            from .config import TrainingError
            raise TrainingError(f"--method {args.method} contradicts {args.hyperparams} (a {config.method} env id)")
        return config
    return TrainConfig(**{k: v for k, v in flags.items() if v is not None}, **common)


def cmd_train(args) -> int:
    from .config import require_rl
    from .training import train

    if args.seeds or args.grid or args.ray:
        from ..cluster.cli import cmd_train_many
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
