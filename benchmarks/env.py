"""WaiterEnv speed: env steps per second in both action modes, and the env's overhead.

``overhead`` = the env's wall time / bare ``Plant.step`` for the same simulated time (the same
number of 400 us plant steps, a constant torque each, no control, no readouts). Also reported:
``overhead_vs_raw_pybullet`` against bare ``stepSimulation`` calls (as benchmarks/plant.py).
Prints one JSON object as its last line. Target (issue 5): overhead <= 1.25.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pybullet as pb
from tqdm import tqdm

from waiter_env.env import EnvConfig, WaiterEnv
from waiter_env.scenario import load_scenario

ENV_STEPS = 200
REPEATS = 5


def forward_and_back(n: int) -> np.ndarray:
    """A smooth rest-to-rest jerk sequence along s (bang-bang jerk of 1 1/s^3: s from 0 to 0.25 in 2 s)."""
    a = np.zeros((n, 4), np.float32)
    q = n // 4
    a[:q, 0], a[q:3 * q, 0], a[3 * q:4 * q, 0] = 0.001, -0.001, 0.001
    return a


def env_wall(env: WaiterEnv, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        *_, term, _, _ = env.step(a)
        if term:
            env.reset()
    return time.perf_counter() - start


def plant_wall(env: WaiterEnv, steps: int) -> tuple[float, float]:
    """Bare stepping of the env's own plant: Plant.step, and the raw PyBullet calls."""
    plant = env.backend.plant
    plant.reset()
    hold = env.model.gravity_torque(plant.q)
    start = time.perf_counter()
    for _ in range(steps):
        plant.step(hold)
    bare = time.perf_counter() - start
    plant.reset()
    cid, forces = plant.client._client, hold.tolist()
    start = time.perf_counter()
    for _ in range(steps):
        pb.setJointMotorControlArray(plant.robot_id, plant.joints, pb.TORQUE_CONTROL, forces=forces,
                                     physicsClientId=cid)
        pb.stepSimulation(physicsClientId=cid)
    return bare, time.perf_counter() - start


def main() -> None:
    scenario = load_scenario()
    jerk = WaiterEnv(scenario, "jerk")
    torque = WaiterEnv(scenario, "torque", config=EnvConfig(torque_offset="gravity"))
    jerk_actions = forward_and_back(ENV_STEPS)
    torque_actions = np.zeros((ENV_STEPS, 6), np.float32)
    plant_steps = ENV_STEPS * jerk.n_inner
    best = {"jerk": np.inf, "torque": np.inf, "bare": np.inf, "raw": np.inf}
    try:
        for _ in tqdm(range(REPEATS), desc="env benchmark"):
            best["jerk"] = min(best["jerk"], env_wall(jerk, jerk_actions))
            best["torque"] = min(best["torque"], env_wall(torque, torque_actions))
            bare, raw = plant_wall(jerk, plant_steps)
            best["bare"], best["raw"] = min(best["bare"], bare), min(best["raw"], raw)
    finally:
        jerk.close()
        torque.close()
    sim_s = plant_steps * scenario.plant.dt_s
    result = {"jerk_steps_per_s": round(ENV_STEPS / best["jerk"], 1),
              "torque_steps_per_s": round(ENV_STEPS / best["torque"], 1),
              "overhead": round(best["jerk"] / best["bare"], 3),
              "overhead_torque_mode": round(best["torque"] / best["bare"], 3),
              "overhead_vs_raw_pybullet": round(best["jerk"] / best["raw"], 3),
              "jerk_rtf": round(sim_s / best["jerk"], 2), "bare_plant_rtf": round(sim_s / best["bare"], 2),
              "env_steps": ENV_STEPS, "plant_steps_per_env_step": jerk.n_inner}
    print(f"jerk mode {result['jerk_steps_per_s']} steps/s, torque mode {result['torque_steps_per_s']} "
          f"steps/s; overhead {result['overhead']} x bare Plant.step")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
