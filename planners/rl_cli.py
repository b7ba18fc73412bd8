"""`waiter train` (PPO/SAC on WaiterEnv) and `waiter bench` (planner vs. baselines vs. RL)."""
from __future__ import annotations

import argparse
from pathlib import Path

from waiter_env.scenario import PAPER_SCENARIO


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train a PPO (or SAC) policy on WaiterEnv in jerk mode",
        description="Train stable-baselines3 PPO (default) or SAC on WaiterEnv ('jerk' actions) in "
                    "SubprocVecEnv workers (forkserver), seeded; writes the policy zip, checkpoints, "
                    "curve.png and train.json to --out, all atomically.",
        epilog="example (the shipped policy): waiter train --steps 100000 --envs 2 --seed 0 --out logs/train")
    p.add_argument("--algo", choices=("ppo", "sac"), default="ppo", help="algorithm (default ppo)")
    p.add_argument("--steps", type=int, default=100_000, help="environment steps in total (default 100000)")
    p.add_argument("--envs", type=int, default=2, help="SubprocVecEnv workers (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the policy and the envs (default 0)")
    p.add_argument("--scenario", default=str(PAPER_SCENARIO), help="scenario TOML (default: the paper's)")
    p.add_argument("--failure-penalty", type=float, default=100.0,
                   help="the training env's failure penalty (default 100; WaiterEnv's own is 10)")
    p.add_argument("--checkpoint-every", type=int, default=25_000, help="steps between checkpoints (0: none)")
    p.add_argument("--out", type=Path, default=Path("logs/train"), help="output folder (default logs/train)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "bench", help="planner vs. TOPP-RA level tray vs. RL vs. a slow naive motion, on randomized scenarios",
        description="Run the time-optimal plan, the TOPP-RA level-tray baseline, the RL policy and a slow "
                    "level-tray motion on the paper's scenario and seeded randomized variants (mu +-15 %, "
                    "cup positions +-10 mm, arm and payload mass +-10 %); writes bench.csv, bench.md, "
                    "bench.json and bench.png to --out.",
        epilog="example: waiter bench --out logs/bench --episodes 20")
    p.add_argument("--out", type=Path, default=Path("logs/bench"), help="output folder (default logs/bench)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per method and scenario family (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the randomized scenarios (default 0)")
    p.add_argument("--policy", type=Path, default=None, help="RL policy zip (default: the shipped PPO policy)")
    p.add_argument("--scenario", default=str(PAPER_SCENARIO), help="nominal scenario TOML (default: the paper's)")
    p.add_argument("--families", default="paper,randomized",
                   help="comma-separated scenario families: paper, randomized (default both)")
    p.add_argument("--methods", default=None,
                   help="comma-separated subset of planner,toppra,rl,naive (default all four)")
    p.set_defaults(func=cmd_bench)


def cmd_train(args) -> int:
    from .rl import TrainConfig, require_rl, train

    require_rl("training")

    config = TrainConfig(algo=args.algo, total_steps=args.steps, n_envs=args.envs, seed=args.seed,
                         scenario=str(args.scenario), checkpoint_every=args.checkpoint_every,
                         failure_penalty=args.failure_penalty)
    result = train(config, args.out)
    tail = result.episode_returns[-20:]
    mean = f"{tail.mean():.2f}" if len(tail) else "n/a"
    print(f"trained {config.algo.upper()} for {result.model.num_timesteps} steps in {result.wall_s:.0f} s "
          f"({result.steps_per_s:.0f} steps/s, {config.n_envs} workers); {len(result.episode_returns)} episodes, "
          f"mean return of the last 20: {mean}")
    print(f"policy: {result.files['policy']}  curve: {result.files['curve']}")
    return 0


def cmd_bench(args) -> int:
    from .bench import BenchConfig, run_bench

    config = BenchConfig.from_cli(args.episodes, args.seed, args.policy, args.scenario, args.families,
                                  args.methods)
    if "rl" in config.methods:
        from waiter_env.errors import MissingExtraError

        from .rl import require_rl

        try:
            require_rl("the method rl")
        except MissingExtraError as exc:
            others = ",".join(m for m in config.methods if m != "rl") or "planner"
            raise MissingExtraError(f"{exc}, or leave rl out: --methods {others}") from None
    report = run_bench(config, args.out)
    print(report.markdown)
    print(f"wrote {', '.join(str(p) for p in report.files.values())}")
    return 0
