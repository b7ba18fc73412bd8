"""Training throughput of PPO on WaiterEnv (jerk mode) with 1 and with 2 SubprocVecEnv workers.

Each run trains a fresh, seeded PPO for STEPS environment steps (rollouts and updates included,
one torch thread in the learner) after a short warm-up run that starts the forkserver workers.
Prints one JSON object as its last line: steps_per_s_1, steps_per_s_2, ratio = the second over
the first, and the cores seen. Target (issue 7): ratio >= 1.7 (needs two otherwise idle cores).
For the Amdahl picture it also gives rollout_steps_per_s_1/_2: the SubprocVecEnv workers alone,
stepped with seeded random actions (no learner), and update_fraction_1: the share of the 1-worker
training time that is not env stepping (PPO updates, the learner's forward passes).
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from planners.rl import TrainConfig, train, vector_env

STEPS = 4096
N_STEPS = 512  # rollout length per worker: 4096 steps = 8 rollouts with 1 worker, 4 with 2


def throughput(n_envs: int) -> float:
    cfg = TrainConfig(total_steps=STEPS, n_envs=n_envs, n_steps=N_STEPS, batch_size=256, seed=0,
                      checkpoint_every=0, progress=True)
    return train(cfg).steps_per_s


def rollout_throughput(n_envs: int, steps: int = 1024) -> float:
    """Env steps/s of n_envs SubprocVecEnv workers under seeded random actions."""
    venv = vector_env(TrainConfig().scenario, n_envs, seed=0)
    try:
        venv.reset()
        rng = np.random.default_rng(0)
        start = time.perf_counter()
        for _ in range(steps // n_envs):
            venv.step(rng.uniform(-0.2, 0.2, (n_envs, 4)).astype(np.float32))
        return steps / (time.perf_counter() - start)
    finally:
        venv.close()


def main() -> None:
    train(TrainConfig(total_steps=N_STEPS, n_envs=1, n_steps=N_STEPS, checkpoint_every=0, progress=False))
    one = throughput(1)
    two = throughput(2)
    env_one, env_two = rollout_throughput(1), rollout_throughput(2)
    print(json.dumps({"steps_per_s_1": round(one, 1), "steps_per_s_2": round(two, 1),
                      "ratio": round(two / one, 3), "rollout_steps_per_s_1": round(env_one, 1),
                      "rollout_steps_per_s_2": round(env_two, 1), "rollout_ratio": round(env_two / env_one, 3),
                      "update_fraction_1": round(1.0 - one / env_one, 3), "cpu_count": os.cpu_count(),
                      "load_average_1min": round(os.getloadavg()[0], 2), "steps": STEPS}))


if __name__ == "__main__":
    main()
