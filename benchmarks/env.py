"""WaiterEnv speed: env steps per second in both action modes, and the env's overhead.

``overhead`` = the env's wall time per step (jerk mode) / bare ``Plant.step`` for the same
simulated time and the same motion (the env's 25 plant steps of 400 us, their torques replayed
open loop from the same start: no control, no IK, no readouts), the median over chunks measured
alternately so that load from other processes hits both alike. The motion matters: PyBullet's
solver stops early on a still arm, so a held arm would be a cheaper baseline than a moving one. Also given:
the torque mode's overhead, and both against raw ``stepSimulation`` calls (as benchmarks/plant.py)
on a plant of their own, with the same net torques. Each replaying plant is checked to move as
the env's does, bit for bit (``*_steps_replayed_otherwise``, 0; else the run fails).
``overhead_floor_jerk``: what no rewrite of the env's Python can go below, against the bare
steps of the same motion. It is the step's work that physics and the control law need, on a third
plant from the same start, so with the same motion: the wrist IK at the step's end, the 25
feed-forward torques (``pin.rnea``), the 25 plant steps under the feedback law
(``Plant.step_feedback``), the cup forces at the step's end and the cups' read. The reference's
interpolation, the ratios, reward, observation and info are left out. The gap between the two
overheads is the env's own Python. The floor runs in a pass of its own after each jerk pass
(``floor_pass``), alternating with the bare steps as the env does: stepped in the env's pass, a
third plant evicted more of the env's caches between its steps and raised ``overhead_jerk`` by
about 0.013 (8 alternating passes each way, every pair higher with it).
Resets (issue 14): resets per second and the growth of the process's resident memory per 1000
resets (after 50 warm-up resets), for the default env and the randomized one (a new world, truth
and URDF each reset). Target: 5000 resets grow RSS by < 2 MB, i.e. < 0.4 MB per 1000.
Prints one JSON object as its last line and exits 1, naming each, if a target is missed (issue
31): overhead_jerk <= 1.10, a reset of the default env <= 4.4 ms, and RSS growth < 0.4 MB per 1000
resets.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np
import pybullet as pb
from tqdm import tqdm

from waiter_env.env.randomization import RandomizeConfig
from waiter_env.env.waiter import EnvConfig, WaiterEnv
from waiter_env.plant.simulation import Plant, PlantConfig
from waiter_env.scenario import load_scenario

ENV_STEPS = 200
REPEATS = 3
RESETS = 1000


def forward_and_back(n: int) -> np.ndarray:
    """A smooth rest-to-rest jerk sequence along s (bang-bang jerk of 1 1/s^3: s from 0 to 0.25 in 2 s)."""
    a = np.zeros((n, 4), np.float32)
    q = n // 4
    a[:q, 0], a[q:3 * q, 0], a[3 * q:4 * q, 0] = 0.001, -0.001, 0.001
    return a


def interleaved(env: WaiterEnv, blocks: list, bare: Plant, raw: Plant, actions: np.ndarray,
                references: list | None = None) -> tuple[np.ndarray, ...]:
    """Wall times per env step, and of replaying its plant steps (``blocks``, filled by
    ``record_plant_blocks``) on ``bare`` through ``Plant.step``, then on ``raw`` as raw PyBullet
    calls (the same net torques, viscous friction included), right after it: interleaving chunk by
    chunk keeps other load on the machine from biasing the ratio. Both replay the env's motion bit
    for bit; the fourth array counts the steps after which one did not (0 unless the premise
    broke). With ``references`` (jerk mode: the list ``record_references`` fills), the last item
    is the pass's steps for ``floor_pass``; else it is empty."""
    env.reset(seed=0)
    start_q = env.backend.plant.q
    for plant in (bare, raw):
        plant.reset(q0=start_q)
    cid, viscous = raw.client._client, raw.friction.viscous_nm_s_rad
    t_env, t_bare, t_raw, parted, steps = [], [], [], 0, []
    for a in actions:
        blocks.clear()
        start = time.perf_counter()
        *_, term, _, _ = env.step(a)
        t_env.append(time.perf_counter() - start)
        torques = [tau for block_tau, _, _ in blocks for tau in block_tau]
        nets = [(tau - viscous * qd).tolist() for block_tau, qd_start, block_qd in blocks
                for tau, qd in zip(block_tau, np.vstack([qd_start, block_qd[:-1]]))]
        if references is not None:
            steps.append((start_q, torques, references.pop(), env.backend.plant.q))
            start_q = None
        start = time.perf_counter()
        for tau in torques:
            bare.step(tau)
        t_bare.append(time.perf_counter() - start)
        start = time.perf_counter()
        for net in nets:
            pb.setJointMotorControlArray(raw.robot_id, raw.joints, pb.TORQUE_CONTROL, forces=net,
                                         physicsClientId=cid)
            pb.stepSimulation(physicsClientId=cid)
        t_raw.append(time.perf_counter() - start)
        raw._read_joints()
        parted += any(not np.array_equal(plant._q, env.backend.plant._q) for plant in (bare, raw))
        if term:
            env.reset()
            start_q = env.backend.plant.q
            for plant in (bare, raw):
                plant.reset(q0=start_q)
    return np.array(t_env), np.array(t_bare), np.array(t_raw), np.array([parted]), steps


def floor_pass(env: WaiterEnv, floor: Plant, bare: Plant, raw: Plant, steps: list) -> tuple[np.ndarray, ...]:
    """Wall times of the floor of each of a pass's jerk-mode steps (``floor_step`` on ``floor``) and
    of replaying the same plant steps on ``bare``, step by step as ``interleaved`` does, in a pass
    of their own: a third plant stepping in the env's pass would evict more of the env's caches
    between its steps and raise the figure that pass measures. ``raw`` replays them too (untimed,
    through ``Plant.step``), so that as many plants step between two floor steps as between two env
    steps. The plants replay the env's motion bit for bit; the last array counts the steps after
    which one did not."""
    t_floor, t_bare, parted = [], [], 0
    for start_q, torques, reference, q_after in steps:
        if start_q is not None:  # the pass's start, or the env's reset after a step that ended
            for plant in (floor, bare, raw):
                plant.reset(q0=start_q)
        start = time.perf_counter()
        floor_step(env, floor, *reference)
        t_floor.append(time.perf_counter() - start)
        start = time.perf_counter()
        for tau in torques:
            bare.step(tau)
        t_bare.append(time.perf_counter() - start)
        for tau in torques:
            raw.step(tau)
        parted += any(not np.array_equal(plant._q, q_after) for plant in (floor, bare, raw))
    return np.array(t_floor), np.array(t_bare), np.array([parted])


def record_references(env: WaiterEnv) -> list:
    """Make the jerk-mode env keep each step's end state and joint reference (x_end, q, qd, qdd),
    for ``floor_step`` to redo (the list fills as it steps)."""
    reference, kept = env._reference, []
    joints = reference.joints

    def recording(xs, x_end):
        q, qd, qdd = joints(xs, x_end)
        kept.append((x_end.copy(), q, qd, qdd))
        return q, qd, qdd

    reference.joints = recording
    return kept


def floor_step(env: WaiterEnv, floor: Plant, x_end, q, qd, qdd) -> None:
    """The floor of one jerk-mode step (module docstring), on the plant ``floor``. The IK runs
    afresh; the env's cache keeps that point (its key is the point, so the env's results stay)."""
    env._reference._cache = None
    env._reference.arm_point(x_end)
    law = env.backend.pd.block_law(q, qd, env.feedforward.torque(q, qd, qdd))
    floor.step_feedback(*law)
    env.model.cup_specific_forces(q[-1], qd[-1], qdd[-1])
    floor.cup_readouts()


def record_plant_blocks(env: WaiterEnv) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Make the env's backend keep, per block, each plant step's applied torque (k, 6), the joint
    velocities (6,) at the block's start and after each step (k, 6) (the list fills as it steps;
    nothing is computed inside the env's timed step). Read from the blocks it returns: both modes
    step the plant through ``Plant.step_feedback``, not ``Plant.step``; replaying the saturated
    torque through ``Plant.step`` saturates it again to the same value."""
    backend, blocks = env.backend, []

    def recording(method):
        def run(*args):
            qd_start = backend.plant._qd  # replaced, never written in place, by every plant step
            block = method(*args)
            blocks.append((block.tau_nm, qd_start, block.qd))
            return block
        return run

    backend.track, backend.apply_torque = recording(backend.track), recording(backend.apply_torque)
    return blocks


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def reset_figures(scenario, config: EnvConfig, n: int = RESETS) -> dict:
    """Resets per second and RSS growth per 1000 resets of a WaiterEnv, after 50 warm-up resets."""
    env = WaiterEnv(scenario, config=config)
    try:
        for seed in range(50):
            env.reset(seed=seed)
        before, start = rss_mb(), time.perf_counter()
        for seed in tqdm(range(n), desc="resets", leave=False):
            env.reset(seed=seed)
        wall, grown = time.perf_counter() - start, rss_mb() - before
    finally:
        env.close()
    return {"resets_per_s": round(n / wall, 1), "rss_growth_mb_per_1000_resets": round(grown * 1000 / n, 3)}


def missed_targets(result: dict) -> list[str]:
    """The targets this run missed, each as a line with its figure."""
    misses = [f"{mode} mode: a replaying plant left the env's motion after {result[key]} steps (the "
              f"baseline is not the same motion)" for mode in ("jerk", "torque")
              if result[(key := f"{mode}_steps_replayed_otherwise")]]
    if result["floor_steps_replayed_otherwise"]:
        misses.append(f"the floor's pass: a plant left the env's motion after "
                      f"{result['floor_steps_replayed_otherwise']} steps")
    if result["overhead_jerk"] > 1.10:
        misses.append(f"overhead_jerk {result['overhead_jerk']} > 1.10")
    reset_ms = 1e3 / result["default_resets_per_s"]
    if reset_ms > 4.4:
        misses.append(f"a reset of the default env takes {reset_ms:.2f} ms > 4.4 ms")
    for name in ("default", "randomized"):
        growth = result[f"{name}_rss_growth_mb_per_1000_resets"]
        if growth >= 0.4:
            misses.append(f"{name} env: RSS grows {growth} MB per 1000 resets >= 0.4")
    return misses


def main() -> int:
    scenario = load_scenario()
    resets = {name: reset_figures(scenario, config) for name, config in
              (("default", EnvConfig()), ("randomized", EnvConfig(randomize=RandomizeConfig())))}
    jerk = WaiterEnv(scenario, "jerk")
    torque = WaiterEnv(scenario, "torque", config=EnvConfig(torque_offset="gravity"))
    bare, raw, floor = Plant(scenario), Plant(scenario), Plant(scenario, PlantConfig(visual_shapes=False))
    runs = {"jerk": (jerk, record_plant_blocks(jerk), forward_and_back(ENV_STEPS), record_references(jerk)),
            "torque": (torque, record_plant_blocks(torque), np.zeros((ENV_STEPS, 6), np.float32), None)}
    times, floor_times = {mode: [] for mode in runs}, []
    try:
        for _ in tqdm(range(REPEATS), desc="env benchmark"):
            for mode, (env, blocks, actions, references) in runs.items():
                *figures, steps = interleaved(env, blocks, bare, raw, actions, references)
                times[mode].append(figures)
                if steps:
                    floor_times.append(floor_pass(env, floor, bare, raw, steps))
    finally:
        for closing in (jerk, torque, bare, raw, floor):
            closing.close()
    result = {}
    for mode, chunks in times.items():
        t_env, t_bare, t_raw, parted = (np.concatenate(a) for a in zip(*chunks))
        result[f"{mode}_steps_replayed_otherwise"] = int(parted.sum())
        result[f"{mode}_steps_per_s"] = round(1.0 / np.median(t_env), 1)
        result[f"overhead_{mode}"] = round(float(np.median(t_env / t_bare)), 3)
        result[f"overhead_{mode}_vs_raw_pybullet"] = round(float(np.median(t_env / t_raw)), 3)
        if mode == "jerk":
            result["bare_plant_step_us"] = round(float(np.median(t_bare)) / jerk.n_inner * 1e6, 1)
    t_floor, t_bare, parted = (np.concatenate(a) for a in zip(*floor_times))
    result["overhead_floor_jerk"] = round(float(np.median(t_floor / t_bare)), 3)
    result["floor_steps_replayed_otherwise"] = int(parted.sum())
    result["overhead"] = result["overhead_jerk"]
    result.update(env_steps=ENV_STEPS * REPEATS, plant_steps_per_env_step=jerk.n_inner)
    for name, figures in resets.items():
        result.update({f"{name}_{k}": v for k, v in figures.items()})
    print(f"jerk mode {result['jerk_steps_per_s']} steps/s, torque mode {result['torque_steps_per_s']} "
          f"steps/s; overhead {result['overhead']} x bare Plant.step (median over interleaved chunks), "
          f"its floor {result['overhead_floor_jerk']} x")
    for name, figures in resets.items():
        print(f"{name} env: {figures['resets_per_s']} resets/s, RSS +{figures['rss_growth_mb_per_1000_resets']} MB "
              f"per 1000 resets")
    print(json.dumps(result))
    misses = missed_targets(result)
    for miss in misses:
        print(f"benchmarks/env.py: target missed: {miss}", file=sys.stderr)
    return 1 if misses else 0


if __name__ == "__main__":
    sys.exit(main())
