"""The from-scratch path PPO's learning curve: success and t_e of each checkpoint against env steps.

Each run folder of ``waiter train --method path --seeds ...`` (``seed_N/``) holds the checkpoints
SB3's CheckpointCallback saved and the final policy. Every one of them, and the interface's zero
action (the reference, at 0 steps), plays the same episodes deterministically on WaiterPath-v0's
training distribution (the paper's world and randomized ones), from reset seeds the bench never
uses. Prints one row per checkpoint (mean and spread over the runs), writes
``learning_curve.png`` and ``learning_curve.json`` to --out, and exits 1 if the last checkpoints'
mean misses --min-success or --max-t-e (naming which).
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from planners.rl import load_meta, load_model
from planners.rl.path import PathConfig, WaiterPathEnv
from waiter_env.atomic import write_json
from waiter_env.figures import new_figure, save_png

EVAL_SEED = 90_000  # reset seeds EVAL_SEED + i: not the bench's, not training's (seed + i)


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """(steps, zip) of a run's checkpoints and its final policy, by steps."""
    found = [(int(re.search(r"_(\d+)_steps", p.name).group(1)), p) for p in (run / "checkpoints").glob("*_steps.zip")]
    final = run / "path_ppo_waiter.zip"
    if not final.is_file():
        raise SystemExit(f"learning_curve: no final policy {final}")
    found.append((int(load_meta(final)["steps"]), final))
    return sorted(found)


def play(env: WaiterPathEnv, model, episodes: int) -> tuple[float, float]:
    """(success rate, mean t_e of the successes) of ``model`` (None: the zero action)."""
    wins, times = 0, []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        while True:
            action = np.zeros(2, np.float32) if model is None else model.predict(obs, deterministic=True)[0]
            obs, _, term, trunc, info = env.step(action)
            if term or trunc:
                break
        if info["is_success"]:
            wins += 1
            times.append(info["t_s"])
    return wins / episodes, float(np.mean(times)) if times else float("nan")


def plot(curve: dict, path: Path) -> None:
    fig = new_figure((9, 3.6))
    ax_s, ax_t = fig.subplots(1, 2)
    ref = curve["reference"]
    for run, points in curve["runs"].items():
        steps = [0] + [p["steps"] for p in points]  # 0 steps: the zero action
        ax_s.plot(steps, [100 * ref["success"]] + [100 * p["success"] for p in points], ".-", alpha=0.6, label=run)
        ax_t.plot(steps, [ref["t_e_s"]] + [p["t_e_s"] for p in points], ".-", alpha=0.6, label=run)
    ax_t.axhline(ref["t_e_s"], color="0.4", ls=":", label="zero action (rl-reference)")
    ax_s.set_ylabel("success (%)")
    ax_t.set_ylabel("mean t_e of the successes (s)")
    for ax in (ax_s, ax_t):
        ax.set_xlabel("environment steps")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"PPO from scratch on WaiterPath-v0: {curve['episodes']} deterministic episodes per checkpoint")
    save_png(fig, path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (seed_N/ of waiter train --seeds)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per checkpoint (default 10)")
    parser.add_argument("--out", type=Path, default=Path("logs"), help="output folder (default logs)")
    parser.add_argument("--min-success", type=float, default=0.9)
    parser.add_argument("--max-t-e", type=float, default=2.5)
    args = parser.parse_args()
    for run in args.runs:
        if not run.is_dir():
            raise SystemExit(f"learning_curve: no run folder {run}")
    found = {run.name: checkpoints(run) for run in args.runs}
    config = PathConfig.from_dict(load_meta(found[args.runs[0].name][-1][1])["path_config"])
    env = WaiterPathEnv(families=("paper", "randomized"), config=config)
    bar = tqdm(total=(1 + sum(map(len, found.values()))) * args.episodes, unit="episode", file=sys.stderr)
    try:
        success, t_e = play(env, None, args.episodes)
        bar.update(args.episodes)
        curve = {"episodes": args.episodes, "eval_seed": EVAL_SEED, "reference": {"success": success, "t_e_s": t_e},
                 "runs": {}}
        for name, points in found.items():
            curve["runs"][name] = []
            for steps, path in points:
                success, t_e = play(env, load_model(path), args.episodes)
                curve["runs"][name].append({"steps": steps, "success": success, "t_e_s": t_e})
                bar.update(args.episodes)
    finally:
        bar.close()
        env.close()
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "learning_curve.json", curve)
    plot(curve, args.out / "learning_curve.png")
    print(f"| steps | success (mean, spread over {len(found)} runs) | mean t_e (s) |")
    print("|---|---|---|")
    print(f"| 0 (zero action) | {curve['reference']['success']:.0%} | {curve['reference']['t_e_s']:.3f} |")
    rows = list(zip(*curve["runs"].values()))
    for row in rows:
        s, t = np.array([p["success"] for p in row]), np.array([p["t_e_s"] for p in row])
        print(f"| {row[0]['steps']} | {s.mean():.0%} ± {s.std():.0%} | {np.nanmean(t):.3f} ± {np.nanstd(t):.3f} |")
    last = rows[-1]
    success = float(np.mean([p["success"] for p in last]))
    t_e = float(np.nanmean([p["t_e_s"] for p in last]))
    failed = [f"success {success:.0%} < {args.min_success:.0%}"] * (success < args.min_success) + \
             [f"mean t_e {t_e:.3f} s > {args.max_t_e} s"] * (not t_e <= args.max_t_e)
    print(f"wrote {args.out / 'learning_curve.png'} and {args.out / 'learning_curve.json'}")
    if failed:
        print("learning_curve: the final policies miss: " + "; ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
