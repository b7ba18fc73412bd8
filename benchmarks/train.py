"""Training throughput of the shipped RL method (residual PPO) with 1 and with 2 SubprocVecEnv workers.

Each run trains a fresh, seeded PPO for --steps environment steps (rollouts and updates
included) after a short warm-up run that starts the forkserver workers. What makes 2 workers
scale (issue 14, item 7): one env per worker process, one torch thread in the learner and
OMP/BLAS at one thread in the workers (``planners.rl``), a rollout of n_steps = 1024 per
worker, so the learner's update (10 epochs over the batch) is small against the collection, and
each worker pinned to a core of its own (``TrainConfig.pin_workers``; --no-pin leaves them to the
scheduler, which moves them between the two cores whenever the learner, a third process, wakes).
The residual env plans each training world with TOPP-RA (about a second); the measured run
keeps one world (``paper_probability = 1``) so the figure is env stepping and learning alone.

The two are measured in interleaved pairs (1 worker, then 2 workers, --repeats times), because
the machine's speed drifts by more than the difference sought: each pair's ratio compares runs a
minute apart. Prints one JSON object as its last line: steps_per_s_1, steps_per_s_2 (medians),
ratio = the median of the pairs' ratios, the second over the first (target >= 1.7 on two
otherwise idle cores; exits 1 below it), ratios (each pair's), rollout_steps_per_s_1/_2 (the workers
alone under seeded random actions: the Amdahl picture), update_fraction_1 (the share of the
1-worker time not spent stepping envs), the cores seen and the 1-minute load average before
and after (other processes on the machine lower the ratio: quote it with the load).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from planners.rl import TrainConfig, train, vector_env
from planners.rl.residual import ResidualConfig

N_STEPS = 1024  # rollout length per worker
TARGET_RATIO = 1.7  # issue 14: 2 workers' steps/s over 1 worker's, pinned


def config(n_envs: int, steps: int, pin: bool = True) -> TrainConfig:
    return TrainConfig(total_steps=steps, n_envs=n_envs, n_steps=N_STEPS, batch_size=256, seed=0,
                       checkpoint_every=0, eval_every=0, eval_episodes=1, progress=True,
                       residual=ResidualConfig(paper_probability=1.0), pin_workers=pin)


def throughput(n_envs: int, steps: int, pin: bool) -> float:
    return train(config(n_envs, steps, pin)).steps_per_s


def rollout_throughput(n_envs: int, steps: int, pin: bool) -> float:
    """Env steps/s of n_envs SubprocVecEnv workers under seeded random actions."""
    venv = vector_env(config(n_envs, steps, pin))
    try:
        venv.reset()
        rng = np.random.default_rng(0)
        start = time.perf_counter()
        for _ in range(steps // n_envs):
            venv.step(rng.uniform(-0.2, 0.2, (n_envs, 3)).astype(np.float32))
        return steps / (time.perf_counter() - start)
    finally:
        venv.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=16384, help="env steps per measured run (default 16384)")
    parser.add_argument("--repeats", type=int, default=3, help="(1 worker, 2 workers) pairs, interleaved (default 3)")
    parser.add_argument("--no-pin", action="store_true", help="workers unpinned (TrainConfig default)")
    args = parser.parse_args()
    pin = not args.no_pin
    load_before = os.getloadavg()[0]
    train(dataclasses.replace(config(1, N_STEPS, pin), progress=False))
    # 1 worker collects whole rollouts of N_STEPS, 2 workers of 2 N_STEPS: the same steps for both
    steps = max(2 * N_STEPS, args.steps // (2 * N_STEPS) * 2 * N_STEPS)
    pairs = [(throughput(1, steps, pin), throughput(2, steps, pin)) for _ in range(max(args.repeats, 1))]
    one, two = (float(np.median([p[k] for p in pairs])) for k in (0, 1))
    ratios = [b / a for a, b in pairs]
    env_one, env_two = rollout_throughput(1, 1024, pin), rollout_throughput(2, 1024, pin)
    print(json.dumps({"steps_per_s_1": round(one, 1), "steps_per_s_2": round(two, 1),
                      "ratio": round(float(np.median(ratios)), 3), "ratios": [round(r, 3) for r in ratios],
                      "rollout_steps_per_s_1": round(env_one, 1), "rollout_steps_per_s_2": round(env_two, 1),
                      "rollout_ratio": round(env_two / env_one, 3), "update_fraction_1": round(1.0 - one / env_one, 3),
                      "cpu_count": os.cpu_count(), "load_average_1min_before": round(load_before, 2),
                      "load_average_1min_after": round(os.getloadavg()[0], 2), "steps": steps,
                      "repeats": len(pairs), "pin_workers": pin}))
    ratio = float(np.median(ratios))
    if ratio < TARGET_RATIO:
        print(f"benchmarks/train.py: target missed: 2 workers train {ratio:.3f}x as fast as 1, "
              f"< {TARGET_RATIO} (load average {os.getloadavg()[0]:.2f}: other load lowers it)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
