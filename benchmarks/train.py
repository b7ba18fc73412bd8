"""Training throughput of PPO on WaiterEnv (jerk mode) with 1 and with 2 SubprocVecEnv workers.

Each run trains a fresh, seeded PPO for STEPS environment steps (rollouts and updates included,
one torch thread in the learner) after a short warm-up run that starts the forkserver workers.
Prints one JSON object as its last line: steps_per_s_1, steps_per_s_2, ratio = the second over
the first, and the cores seen. Target (issue 7): ratio >= 1.7 (needs two otherwise idle cores).
"""
from __future__ import annotations

import json
import os

from planners.rl import TrainConfig, train

STEPS = 4096
N_STEPS = 512  # rollout length per worker: 4096 steps = 8 rollouts with 1 worker, 4 with 2


def throughput(n_envs: int) -> float:
    cfg = TrainConfig(total_steps=STEPS, n_envs=n_envs, n_steps=N_STEPS, batch_size=256, seed=0,
                      checkpoint_every=0, progress=True)
    return train(cfg).steps_per_s


def main() -> None:
    train(TrainConfig(total_steps=N_STEPS, n_envs=1, n_steps=N_STEPS, checkpoint_every=0, progress=False))
    one = throughput(1)
    two = throughput(2)
    print(json.dumps({"steps_per_s_1": round(one, 1), "steps_per_s_2": round(two, 1),
                      "ratio": round(two / one, 3), "cpu_count": os.cpu_count(), "steps": STEPS}))


if __name__ == "__main__":
    main()
