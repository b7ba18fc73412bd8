"""The training and evaluation envs: SB3's ``make_vec_env`` over forkserver workers, the
scratch method's scaled observation, and ``is_success``."""
from __future__ import annotations

import os

import gymnasium as gym
import numpy as np

from waiter_env.env.reward import RewardConfig
from waiter_env.env.waiter import EnvConfig, WaiterEnv
from waiter_env.scenario import PAPER_SCENARIO

from .config import ENV_IDS, EPISODE_S, TrainConfig


def observation_scale(env: WaiterEnv) -> np.ndarray:
    """Fixed divisors (obs_dim,) that bring WaiterEnv's observation to order one.

    Rates and accelerations by their limits, angles by pi, cup offsets by 10 mm (the failure
    slip), time by the 4 s episode limit.
    """
    lim = env.scenario.limits
    blocks = {
        "path": [1.0, 2.0, lim.s_dd_max_1_s2],
        "wrist": [np.pi] * 3 + list(lim.qd_max_rad_s[3:]) + [lim.wrist_qdd_max_rad_s2] * 3,
        "joints": [np.pi] * 6 + list(lim.qd_max_rad_s),
        "cups": [env.config.termination.failure_slip_m] * (2 * env.backend.n_cups),
        "time": [EPISODE_S],
    }
    return np.concatenate([np.asarray(blocks[name], float) for name, _ in env.layout])


class ScaledObservation(gym.ObservationWrapper):
    """WaiterEnv's observation divided by ``observation_scale`` (float32 for the MLP)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.scale = observation_scale(env.unwrapped)
        space = env.observation_space
        self.observation_space = gym.spaces.Box((space.low / self.scale).astype(np.float32),
                                                (space.high / self.scale).astype(np.float32), dtype=np.float32)

    def observation(self, observation):
        return (np.asarray(observation, float) / self.scale).astype(np.float32)


class SuccessInfo(gym.Wrapper):
    """Puts WaiterEnv's success under Gymnasium's and SB3's ``info["is_success"]`` (a WaiterEnv
    that writes it already is left as it is)."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        if "is_success" not in info:
            info = {**info, "is_success": bool(info.get("success", False))}
        return obs, r, term, trunc, info


def scratch_wrapper(env: gym.Env) -> gym.Env:
    """The scratch method's wrappers over Monitor(WaiterEnv): scaled observation, is_success."""
    return SuccessInfo(ScaledObservation(env))


def training_env_config(failure_penalty: float) -> EnvConfig:
    """EnvConfig of the scratch training envs: the default reward with another failure penalty."""
    return EnvConfig(reward=RewardConfig(failure_penalty=failure_penalty))


def make_env(scenario: str = str(PAPER_SCENARIO), config: EnvConfig | None = None) -> gym.Env:
    """The scratch method's env: Waiter-v0 (jerk mode, 4 s limit) with scaled observations."""
    return scratch_wrapper(gym.make(ENV_IDS["scratch"], scenario=scenario, action_mode="jerk", config=config))


def env_kwargs(config: TrainConfig) -> dict:
    """gym.make keywords of the training env of ``config.method``."""
    if config.method in ("residual", "path"):
        return {"scenario": config.scenario, "config": getattr(config, config.method)}
    return {"scenario": config.scenario, "action_mode": "jerk", "config": training_env_config(config.failure_penalty)}


def _single_threaded_children() -> None:
    """Forkserver workers inherit the environment: keep BLAS/OpenMP in them to one thread each,
    so that two workers use two cores and no more (set only what the user has not set)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def vector_env(config: TrainConfig, n_envs: int | None = None, seed: int | None = None):
    """``n_envs`` training envs of ``config`` by SB3's ``make_vec_env`` from the env id, in
    SubprocVecEnv workers (forkserver), each in Monitor, seeded seed, seed + 1, ..."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    _single_threaded_children()
    venv = make_vec_env(config.env_id, n_envs=n_envs or config.n_envs, seed=config.seed if seed is None else seed,
                        env_kwargs=env_kwargs(config), vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "forkserver"},
                        wrapper_class=scratch_wrapper if config.method == "scratch" else None)
    if config.pin_workers:
        pin_processes([p.pid for p in venv.processes])
    return venv


def pin_processes(pids: list[int]) -> None:
    """Process i on CPU i of those this process may use (round robin over them)."""
    cpus = sorted(os.sched_getaffinity(0))
    for i, pid in enumerate(pids):
        os.sched_setaffinity(pid, {cpus[i % len(cpus)]})


def eval_env(config: TrainConfig, seed: int):
    """One evaluation env of ``config`` in this process (DummyVecEnv of Monitor), seeded."""
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env(config.env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs(config),
                        wrapper_class=scratch_wrapper if config.method == "scratch" else None)


