"""Reinforcement learning on WaiterEnv with stable-baselines3: residual RL (the method that
succeeds) and the from-scratch baseline.

Two methods (``TrainConfig.method``):

``"residual"`` (default, ``planners.rl_residual``): PPO learns bounded corrections to a reference
    motion, TOPP-RA's level-tray timing plus one physics rule for the tilt. Its action is the
    rate of the reference's clock and a tray tilt about E's x and y axes added to the rule's.
    Why this works where from-scratch PPO does not: the reference already reaches s = 1 at rest
    (zero action is TOPP-RA's timing with the rule's tilt), so every episode the agent tries is
    nearly a success and the reward teaches what TOPP-RA lacks: friction margin and speed. The
    level tray runs each cup at 0.88-0.89 of mu, so a robot 5-20 % off its model slides a cup on
    45 % of the bench's randomized worlds. A cup sticks while |f_t| <= mu f_n for its specific
    force f = a - g in E (eq. 18), and leaning the tray's normal toward a - g trades tangential
    for normal force: the margin the agent spends on speed where it can and saves where it must
    (the start, the final deceleration). What it knows: the nominal model (TOPP-RA at 90 %
    limits, the level-tray IK, the tray's angular Jacobian, the nominal specific forces), the
    true mu and cup positions; never the true robot.
    PPO rather than SAC: the action is smooth and low-dimensional, episodes are long (300 steps)
    and the env is slow (100-200 steps/s per core), so PPO's on-policy batches from 2 workers
    spend the cores on stepping, where SAC's gradient step per env step would make the learner
    the bottleneck. Domain randomization (the bench's randomized family) replaces a speed
    curriculum: the reference starts at TOPP-RA's speed already.
``"scratch"``: PPO (or SAC) on WaiterEnv's own jerk action and reward with a failure penalty of
    100, observations divided by fixed scales from the scenario's limits (``observation_scale``).
    Kept as a second row because it shows what the residual's reference buys: the shipped one
    (100k steps) moves the tray and slides a cup off within half a second.

Training runs the envs in ``SubprocVecEnv`` workers (start method "forkserver": PyBullet is not
fork-safe; the ids are of the ``"module:env_id"`` form, so a fresh worker imports the package that
registers them), made by SB3's ``make_vec_env`` (which wraps each in SB3's ``Monitor``) and
seeded (worker i gets seed + i). SB3's ``EvalCallback`` (success from ``info["is_success"]``) and
``CheckpointCallback`` (saving atomically) run beside a tqdm bar. ``train`` writes the policy zip
with a JSON sidecar naming the algorithm and method (``load_model`` reads it, never guesses),
``best_model.zip``, ``train.json`` (config, curve, wall time, final evaluation) and ``curve.png``.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from waiter_env.atomic import atomic_path, write_json
from waiter_env.env.protocols import require_extra
from waiter_env.env.reward import RewardConfig
from waiter_env.env.waiter import EnvConfig, WaiterEnv
from waiter_env.errors import WaiterError
from waiter_env.figures import new_figure, save_png
from waiter_env.scenario import PAPER_SCENARIO, load_scenario

from .rl_residual import ResidualConfig

ALGORITHMS = ("ppo", "sac")
METHODS = ("residual", "scratch")
ENV_IDS = {"scratch": "waiter_env:waiter_env/Waiter-v0", "residual": "planners.rl_residual:WaiterResidual-v0"}
RL_MODULES = ("torch", "stable_baselines3")  # the [rl] extra: pip install "waiter[rl]"
ASSETS = Path(__file__).resolve().parent / "assets"
SHIPPED_POLICY = ASSETS / "ppo_waiter.zip"  # the from-scratch PPO
SHIPPED_RESIDUAL_POLICY = ASSETS / "residual_ppo_waiter.zip"
SHIPPED_HYPERPARAMS = ASSETS / "residual_ppo.yml"
SHIPPED_SCRATCH_HYPERPARAMS = ASSETS / "scratch_ppo.yml"
EPISODE_S = 4.0  # Waiter-v0's time limit, for the time observation's scale


class TrainingError(WaiterError, ValueError):
    """A training option is out of range, or a policy file cannot be used."""


def require_rl(what: str = "reinforcement learning") -> None:
    """Raise a one-line ``MissingExtraError`` naming the [rl] extra if torch or SB3 is missing."""
    require_extra("rl", RL_MODULES, what)


@dataclass(frozen=True)
class TrainConfig:
    """How ``train`` runs (validated on construction).

    Attributes:
        method: "residual" (default) or "scratch" (module docstring).
        algo: "ppo" (default) or "sac".
        total_steps: environment steps over all workers.
        n_envs: SubprocVecEnv workers, one env each.
        seed: seeds the policy, the optimizer and worker i's env (seed + i).
        scenario: nominal scenario TOML path.
        net_arch: hidden layer sizes of the policy and value MLPs.
        learning_rate, n_steps (PPO rollout per worker), batch_size, n_epochs, gamma, gae_lambda,
            ent_coef, clip_range, log_std_init: SB3's PPO (SAC uses learning_rate, batch_size, gamma).
        failure_penalty: "scratch": the training env's failure penalty (EnvConfig.reward); WaiterEnv's
            10 is less than a clumsy attempt costs in slip and limit penalties, 100 makes failing the
            worst choice. Evaluation uses the env's default reward.
        residual: "residual": the action ranges, worlds and training reward (ResidualConfig).
        checkpoint_every: environment steps between checkpoints (0: none).
        eval_every: environment steps between EvalCallback evaluations (0: none).
        eval_episodes: episodes per evaluation and in the final one.
        tensorboard: a folder for SB3's TensorBoard log (None: none; needs tensorboard).
        progress: show a tqdm bar.
        torch_threads: torch threads in the learner process (1 leaves the cores to the workers).
        pin_workers: pin worker i to CPU i (of those this process may use, round robin; Linux). For
            a machine the training has to itself: the workers stop migrating between cores, which
            the learner, a third process, otherwise makes them do. Not under Ray, whose trainings
            share a machine's CPUs.
    """

    method: str = "residual"
    algo: str = "ppo"
    total_steps: int = 150_000
    n_envs: int = 2
    seed: int = 0
    scenario: str = str(PAPER_SCENARIO)
    net_arch: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4
    n_steps: int = 1024
    batch_size: int = 256
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    ent_coef: float = 0.0
    clip_range: float = 0.2
    log_std_init: float = -2.0
    failure_penalty: float = 100.0
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    checkpoint_every: int = 25_000
    eval_every: int = 0
    eval_episodes: int = 6
    tensorboard: str | None = None
    progress: bool = True
    torch_threads: int = 1
    pin_workers: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise TrainingError(f"unknown method {self.method!r} (known: {', '.join(METHODS)})")
        if self.algo not in ALGORITHMS:
            raise TrainingError(f"unknown algorithm {self.algo!r} (known: {', '.join(ALGORITHMS)})")
        if self.method == "residual" and self.algo != "ppo":
            raise TrainingError("the residual method trains with ppo (sac: method 'scratch')")
        for name in ("total_steps", "n_envs", "n_steps", "batch_size", "n_epochs", "torch_threads", "eval_episodes"):
            if getattr(self, name) < 1:
                raise TrainingError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("checkpoint_every", "eval_every"):
            if getattr(self, name) < 0:
                raise TrainingError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.gamma <= 1.0:
            raise TrainingError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 < self.gae_lambda <= 1.0:
            raise TrainingError(f"gae_lambda must be in (0, 1], got {self.gae_lambda}")
        if not self.failure_penalty >= 0:
            raise TrainingError(f"failure_penalty must be >= 0, got {self.failure_penalty}")
        for name in ("learning_rate", "clip_range"):
            if not getattr(self, name) > 0:
                raise TrainingError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.ent_coef >= 0:
            raise TrainingError(f"ent_coef must be >= 0, got {self.ent_coef}")
        if self.pin_workers and not hasattr(os, "sched_setaffinity"):
            raise TrainingError("pin_workers needs Linux (os.sched_setaffinity), not available here")

    def check(self) -> None:
        """Validate again (construction already does; kept for callers that build configs by replace)."""
        self.__post_init__()

    @property
    def env_id(self) -> str:
        return ENV_IDS[self.method]


@dataclass
class TrainResult:
    """What ``train`` produced.

    Attributes:
        model: the trained SB3 model.
        policy_path: the policy zip (None without ``out``).
        episode_steps, episode_returns, episode_success: (k,) per training episode (Monitor's).
        wall_s: wall time of ``learn``, s. steps_per_s: env steps per wall second in ``learn``.
        success_rate: the final deterministic evaluation's success rate (eval_episodes episodes).
        t_e_mean_s: its mean time to success, s (nan without a success).
        evaluation: the final evaluation per episode (return, success, t_e, largest slip).
        files: what was written (policy, sidecar, best, curve, meta).
    """

    model: object
    policy_path: Path | None
    episode_steps: np.ndarray
    episode_returns: np.ndarray
    episode_success: np.ndarray
    wall_s: float
    steps_per_s: float
    success_rate: float = float("nan")
    t_e_mean_s: float = float("nan")
    evaluation: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)


# --- hyperparameters (RL Baselines3 Zoo's YAML) ---------------------------------------------
YAML_KEYS = {"n_timesteps": "total_steps", "n_envs": "n_envs", "n_steps": "n_steps", "batch_size": "batch_size",
             "n_epochs": "n_epochs", "gamma": "gamma", "gae_lambda": "gae_lambda", "learning_rate": "learning_rate",
             "ent_coef": "ent_coef", "clip_range": "clip_range", "seed": "seed", "algo": "algo"}
# the YAML's key: rl-zoo3's plain id (registered by importing waiter_env and planners) or the module form
YAML_ENV_IDS = {"waiter_env/Waiter-v0": "scratch", ENV_IDS["scratch"]: "scratch",
                "WaiterResidual-v0": "residual", ENV_IDS["residual"]: "residual"}
SCRATCH_WRAPPER = "planners.rl.scratch_wrapper"


def config_from_hyperparams(path: str | Path, **overrides) -> TrainConfig:
    """A TrainConfig from a YAML in RL Baselines3 Zoo's layout (``planners/assets/*.yml``), the file
    ``python -m rl_zoo3.train -conf FILE`` reads too: one top-level key, the env id (it picks the
    method), with n_timesteps, n_envs, policy ("MlpPolicy"), normalize (false), n_steps,
    batch_size, n_epochs, gamma, gae_lambda, learning_rate, ent_coef, clip_range, policy_kwargs
    ("dict(log_std_init=.., net_arch=dict(pi=[..], vf=[..]))") and env_kwargs, the env's
    constructor arguments: ``config`` (ResidualConfig's fields) for WaiterResidual-v0;
    ``action_mode: jerk`` and ``config: {reward: {failure_penalty: ..}}`` with ``env_wrapper:
    planners.rl.scratch_wrapper`` for Waiter-v0. ``overrides``: TrainConfig fields (None: keep)."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise TrainingError(f"{path}: cannot read the hyperparameters ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or len(doc) != 1:
        raise TrainingError(f"{path}: expected one env id as the top-level key, got {list(doc or {})}")
    (env_id, hp), = doc.items()
    method = YAML_ENV_IDS.get(env_id)
    if method is None:
        raise TrainingError(f"{path}: unknown env id {env_id!r} (known: {', '.join(YAML_ENV_IDS)})")
    hp = dict(hp or {})
    values: dict = {"method": method}
    if hp.pop("policy", "MlpPolicy") != "MlpPolicy":
        raise TrainingError(f"{path}: policy must be MlpPolicy")
    if hp.pop("normalize", False) not in (False, "false"):
        raise TrainingError(f"{path}: normalize: true is rl_zoo3.train's (VecNormalize); waiter train and the bench "
                            f"play policies on the env's own observations, so it takes normalize: false")
    wrapper = hp.pop("env_wrapper", None)
    if wrapper != (SCRATCH_WRAPPER if method == "scratch" else None):
        raise TrainingError(f"{path}: env_wrapper must be {SCRATCH_WRAPPER if method == 'scratch' else 'absent'} "
                            f"for {env_id}, got {wrapper!r}")
    for key, name in YAML_KEYS.items():
        if key in hp:
            value = hp.pop(key)
            kind = {f.name: f.type for f in fields(TrainConfig)}[name]
            values[name] = int(value) if kind == "int" else float(value) if kind == "float" else value
    values.update(_policy_kwargs(path, hp.pop("policy_kwargs", None)))
    values.update(_env_kwargs(path, method, dict(hp.pop("env_kwargs", None) or {})))
    if hp:
        raise TrainingError(f"{path}: unsupported keys {sorted(hp)}")
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**values)


def _policy_kwargs(path: Path, kwargs) -> dict:
    """TrainConfig values of rl-zoo3's policy_kwargs (a Python expression of dicts and lists)."""
    if kwargs is None:
        return {}
    if isinstance(kwargs, str):
        kwargs = eval(kwargs, {"__builtins__": {}}, {"dict": dict})
    kwargs, values = dict(kwargs), {}
    if "log_std_init" in kwargs:
        values["log_std_init"] = float(kwargs.pop("log_std_init"))
    arch = kwargs.pop("net_arch", None)
    if arch is not None:
        values["net_arch"] = tuple(arch["pi"] if isinstance(arch, dict) else arch)
    if kwargs:
        raise TrainingError(f"{path}: unsupported policy_kwargs {sorted(kwargs)}")
    return values


def _env_kwargs(path: Path, method: str, env_kwargs: dict) -> dict:
    """TrainConfig values of the env's constructor arguments (``config_from_hyperparams``)."""
    config = env_kwargs.pop("config", None) or {}
    values: dict = {}
    if method == "residual":
        try:
            values["residual"] = ResidualConfig.from_dict(dict(config))
        except (TypeError, ValueError) as exc:
            raise TrainingError(f"{path}: env_kwargs: {exc}") from None
    else:
        if env_kwargs.pop("action_mode", "jerk") != "jerk":
            raise TrainingError(f"{path}: env_kwargs: the scratch method trains Waiter-v0's jerk action_mode")
        config = dict(config)
        reward = dict(config.pop("reward", None) or {})
        if "failure_penalty" in reward:
            values["failure_penalty"] = float(reward.pop("failure_penalty"))
        if config or reward:
            raise TrainingError(f"{path}: env_kwargs: unsupported config {sorted(config) + sorted(reward)}")
    if env_kwargs:
        raise TrainingError(f"{path}: unsupported env_kwargs {sorted(env_kwargs)}")
    return values


# --- observations of the scratch method ----------------------------------------------------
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
    if config.method == "residual":
        return {"scenario": config.scenario, "config": config.residual}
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


# --- training ------------------------------------------------------------------------------
def build_model(config: TrainConfig, venv):
    """An untrained PPO or SAC model on ``venv`` (CPU), seeded."""
    import torch
    from stable_baselines3 import PPO, SAC

    torch.set_num_threads(config.torch_threads)
    arch = list(config.net_arch)
    tb = tensorboard_folder(config.tensorboard)
    if config.algo == "ppo":
        model = PPO("MlpPolicy", venv, learning_rate=config.learning_rate, n_steps=config.n_steps,
                    batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
                    gae_lambda=config.gae_lambda, ent_coef=config.ent_coef, clip_range=config.clip_range,
                    policy_kwargs={"net_arch": {"pi": arch, "vf": arch}, "log_std_init": config.log_std_init},
                    seed=config.seed, device="cpu", verbose=0, tensorboard_log=tb)
    else:
        model = SAC("MlpPolicy", venv, learning_rate=config.learning_rate, batch_size=config.batch_size,
                    gamma=config.gamma, learning_starts=min(5000, config.total_steps // 4),
                    policy_kwargs={"net_arch": arch}, seed=config.seed, device="cpu", verbose=0, tensorboard_log=tb)
    if tb is None:
        # without one, learn() configures a logger whose folder is a new, empty /tmp/SB3-<date> per run
        from stable_baselines3.common.logger import Logger
        model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def tensorboard_folder(folder: str | None) -> str | None:
    """``folder`` if TensorBoard is importable; else None, with one line on stderr."""
    if folder is None:
        return None
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        print(f"tensorboard is not installed: no TensorBoard log in {folder} (pip install tensorboard)",
              file=sys.stderr)
        return None
    return str(folder)


def policy_meta(config: TrainConfig) -> dict:
    """The sidecar of a policy zip: what ``load_model`` and the bench need to use it."""
    meta = {"algo": config.algo, "method": config.method, "env_id": config.env_id, "seed": config.seed}
    if config.method == "residual":
        meta["residual_config"] = asdict(config.residual)
    return meta


def sidecar_path(path: Path) -> Path:
    return Path(path).with_suffix(".json")


def save_model(model, path: Path, meta: dict | None = None) -> Path:
    """Write the SB3 model zip atomically (temp file in the same folder, then rename), and its JSON
    sidecar (``meta``: at least "algo") beside it."""
    path = Path(path).with_suffix(".zip")
    with atomic_path(path) as tmp:
        model.save(tmp)
    if meta is not None:
        write_json(sidecar_path(path), meta)
    return path


def planned_steps(config: TrainConfig) -> int:
    """Steps ``learn`` will take: PPO collects whole rollouts of n_steps per worker."""
    if config.algo != "ppo":
        return config.total_steps
    batch = config.n_steps * config.n_envs
    return -(-config.total_steps // batch) * batch


def _callbacks(config: TrainConfig, out: Path | None, curve: list):
    """tqdm and the curve, SB3's CheckpointCallback (atomic saves) and EvalCallback."""
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

    meta = policy_meta(config)

    class ProgressCurve(BaseCallback):
        """tqdm bar on stderr; (steps, return, is_success) of each episode Monitor reports."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=planned_steps(config), desc=f"training {config.method} {config.algo.upper()}",
                            unit="step", mininterval=0.5, disable=not config.progress)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    curve.append((self.num_timesteps, float(info["episode"]["r"]), bool(info.get("is_success"))))
            if curve:
                tail = curve[-20:]
                self.bar.set_postfix(ret=f"{np.mean([c[1] for c in tail]):.2f}",
                                     success=f"{np.mean([c[2] for c in tail]):.0%}", refresh=False)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    class AtomicCheckpoint(CheckpointCallback):
        """SB3's CheckpointCallback, saving through ``save_model`` (atomic, with the sidecar)."""

        def _on_step(self) -> bool:
            if self.n_calls % self.save_freq == 0:
                save_model(self.model, Path(self._checkpoint_path(extension="zip")), meta)
            return True

    class SaveBest(BaseCallback):
        """EvalCallback's callback_on_new_best: the best model so far, atomically."""

        def _on_step(self) -> bool:
            save_model(self.model, out / "best_model.zip", {**meta, "eval_mean_reward": self.parent.best_mean_reward,
                                                            "steps": int(self.num_timesteps)})
            return True

    callbacks = [ProgressCurve()]
    per_call = config.n_envs  # callbacks are called once per vectorized step
    if out is not None and config.checkpoint_every:
        callbacks.append(AtomicCheckpoint(max(config.checkpoint_every // per_call, 1), str(out / "checkpoints"),
                                          name_prefix=f"{config.method}_{config.algo}"))
    if config.eval_every:
        callbacks.append(EvalCallback(eval_env(config, config.seed + 10_000), n_eval_episodes=config.eval_episodes,
                                      eval_freq=max(config.eval_every // per_call, 1), deterministic=True,
                                      log_path=None if out is None else str(out / "eval"),
                                      callback_on_new_best=None if out is None else SaveBest(), verbose=0))
    return callbacks


def train(config: TrainConfig, out: str | Path | None = None) -> TrainResult:
    """Train ``config`` (module docstring); with ``out``: policy zip + sidecar, best model,
    checkpoints, eval log, curve.png and train.json. The returned result has the policy path,
    the curve and the final evaluation's success rate and mean t_e.

    Raises:
        TrainingError: a bad option or scenario (one line, before any worker starts).
        MissingExtraError: torch or stable-baselines3 is missing.
    """
    require_rl("training")
    config.check()
    try:
        load_scenario(config.scenario)  # a bad scenario fails here with one line, not in a worker
    except WaiterError as exc:
        raise TrainingError(str(exc)) from None
    out = None if out is None else Path(out)
    venv = vector_env(config)
    curve: list = []
    try:
        model = build_model(config, venv)
        start = time.perf_counter()
        model.learn(total_timesteps=config.total_steps, callback=_callbacks(config, out, curve))
        wall = time.perf_counter() - start
    finally:
        venv.close()
    steps, returns, success = (np.array([c[k] for c in curve], dtype) for k, dtype in ((0, float), (1, float),
                                                                                        (2, bool)))
    result = TrainResult(model, None, steps, returns, success, wall, model.num_timesteps / wall)
    result.evaluation = evaluate(model, config, config.eval_episodes, seed=config.seed + 20_000)
    result.success_rate = float(np.mean(result.evaluation["success"]))
    ok = [t for t, s in zip(result.evaluation["t_e_s"], result.evaluation["success"]) if s]
    result.t_e_mean_s = float(np.mean(ok)) if ok else float("nan")
    if out is not None:
        write_outputs(result, config, out)
    return result


def evaluate(model, config: TrainConfig, episodes: int, seed: int) -> dict:
    """SB3's ``evaluate_policy`` (deterministic) of ``model`` in ``config``'s env, seeded: per
    episode the return, is_success, t_e (s, at the episode's end) and the largest cup slip (m)."""
    from stable_baselines3.common.evaluation import evaluate_policy

    env = eval_env(config, seed)
    ends: list = []

    def on_step(local, _globals):
        if local["done"]:
            info = local["info"]
            ends.append((bool(info.get("is_success")), float(info.get("t_s", np.nan)),
                         float(np.max(info.get("cup_slip_m", [np.nan])))))

    try:
        returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True,
                                     return_episode_rewards=True, callback=on_step)
    finally:
        env.close()
    return {"return": [float(r) for r in returns], "success": [e[0] for e in ends],
            "t_e_s": [e[1] for e in ends], "max_slip_m": [e[2] for e in ends]}


def write_outputs(result: TrainResult, config: TrainConfig, out: Path) -> None:
    """Policy zip + sidecar, curve.png and train.json into ``out``."""
    name = "residual_ppo_waiter" if config.method == "residual" else f"{config.algo}_waiter"
    meta = {**policy_meta(config), "steps": int(result.model.num_timesteps), "wall_s": result.wall_s}
    result.policy_path = save_model(result.model, out / f"{name}.zip", meta)
    png = out / "curve.png"
    plot_curve(result.episode_steps, result.episode_returns, png,
               f"{config.method} {config.algo.upper()} on WaiterEnv (jerk)")
    train_meta = {
        "config": asdict(config), "env_id": config.env_id, "total_steps": int(result.model.num_timesteps),
        "wall_s": result.wall_s, "steps_per_s": result.steps_per_s, "episodes": len(result.episode_returns),
        "final_mean_return_20": float(np.mean(result.episode_returns[-20:])) if len(result.episode_returns) else None,
        "final_success_20": float(np.mean(result.episode_success[-20:])) if len(result.episode_success) else None,
        "evaluation": result.evaluation, "success_rate": result.success_rate, "t_e_mean_s": result.t_e_mean_s,
        "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count(),
        "curve": {"steps": result.episode_steps.tolist(), "returns": result.episode_returns.tolist(),
                  "success": result.episode_success.tolist()}}
    write_json(out / "train.json", train_meta)
    result.files = {"policy": result.policy_path, "sidecar": sidecar_path(result.policy_path), "curve": png,
                    "meta": out / "train.json"}
    if (out / "best_model.zip").is_file():
        result.files["best"] = out / "best_model.zip"


def plot_curve(steps: np.ndarray, returns: np.ndarray, path: Path, title: str) -> None:
    """Episode return against environment steps, with a 20-episode running mean (PNG; drawn on its
    own Agg canvas, matplotlib's global backend is left alone)."""
    fig = new_figure((7, 4), constrained=False)
    ax = fig.subplots()
    if len(returns):
        ax.plot(steps, returns, ".", ms=3, alpha=0.4, label="episode return")
        k = min(20, len(returns))
        smooth = np.convolve(returns, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], smooth, "-", lw=2, label=f"mean of {k}")
        _clip_outliers(ax, returns)
        ax.legend()
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    save_png(fig, path)


def _clip_outliers(ax, returns: np.ndarray, percent: float = 2.0) -> None:
    """Show the returns above their ``percent``-th percentile, so that a few catastrophic episodes do
    not flatten the learning curve; say how many fell below."""
    low, high = np.percentile(returns, percent), returns.max()
    below = int(np.sum(returns < low))
    if below == 0 or high <= low:
        return
    pad = 0.05 * (high - low)
    ax.set_ylim(low - pad, high + pad)
    ax.text(0.01, 0.97, f"{below} episode(s) below {low:.0f} not shown", transform=ax.transAxes, fontsize=8,
            color="0.35", va="top")


# --- trained policies ----------------------------------------------------------------------
def load_meta(path: str | Path) -> dict:
    """The policy's sidecar (``NAME.json`` beside ``NAME.zip``): algo, method, and the residual config."""
    side = sidecar_path(Path(path))
    try:
        meta = json.loads(side.read_text())
    except (OSError, ValueError):
        raise TrainingError(f"{path}: no readable sidecar {side.name} naming the algorithm") from None
    if meta.get("algo") not in ALGORITHMS or meta.get("method", "scratch") not in METHODS:
        raise TrainingError(f"{side}: algo {meta.get('algo')!r} / method {meta.get('method')!r} unknown")
    return meta


def load_model(path: str | Path | None = None):
    """Load the SB3 model of a policy zip (default: the shipped from-scratch PPO) on the CPU, with
    the algorithm its sidecar names."""
    require_rl("the RL policy")
    from stable_baselines3 import PPO, SAC

    path = Path(path) if path is not None else SHIPPED_POLICY
    if not path.is_file():
        raise TrainingError(f"policy file not found: {path}")
    cls = {"ppo": PPO, "sac": SAC}[load_meta(path)["algo"]]
    try:
        return cls.load(path, device="cpu")
    except Exception as exc:  # SB3 raises zipfile, pickle or key errors for a broken file
        raise TrainingError(f"{path}: not a {cls.__name__} policy ({type(exc).__name__})") from None


def residual_config(meta: dict) -> ResidualConfig:
    return ResidualConfig(**meta.get("residual_config", {}))


class RLPolicy:
    """A trained from-scratch SB3 model as a ``waiter_env.env.protocols.Policy`` for WaiterEnv's
    raw observation (scaled here as in training).

    Args:
        env: the WaiterEnv it acts in (for the observation scales).
        model: an SB3 model, or a path to its zip (default: the shipped from-scratch PPO).
        deterministic: act with the mean action.
    """

    def __init__(self, env: WaiterEnv, model=None, deterministic: bool = True):
        self.model = load_model(model) if model is None or isinstance(model, (str, Path)) else model
        self.scale = observation_scale(env.unwrapped)
        if self.model.observation_space.shape != self.scale.shape:
            raise TrainingError(f"the policy expects observations of shape {self.model.observation_space.shape}, "
                                f"the env gives {self.scale.shape}")
        self.deterministic = deterministic

    def predict(self, obs, state=None, episode_start=None, deterministic: bool | None = None):
        """SB3's ``predict`` on WaiterEnv's raw observation: (action, None)."""
        x = (np.asarray(obs, float) / self.scale).astype(np.float32)
        det = self.deterministic if deterministic is None else deterministic
        action, _ = self.model.predict(x, deterministic=det)
        return np.asarray(action, np.float32), None

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.predict(obs)[0]


def residual_policy(env, known, path: str | Path | None = None, model=None, trajectory=None):
    """The residual policy (``planners.rl_residual.ResidualPolicy``) for one known world.

    Args:
        env: the WaiterEnv it acts in.
        known: the Scenario as the method knows it.
        path: the policy zip (default: the shipped residual PPO); its sidecar gives the config.
        model: an already loaded model of ``path``.
        trajectory: the known world's TOPP-RA reference (default: planned here).
    """
    from .rl_residual import ResidualPolicy, ResidualReference

    path = Path(path) if path is not None else SHIPPED_RESIDUAL_POLICY
    meta = load_meta(path)
    if meta.get("method") != "residual":
        raise TrainingError(f"{path}: a {meta.get('method')!r} policy, not a residual one")
    model = model if model is not None else load_model(path)
    reference = ResidualReference(known, trajectory, control_dt_s=env.unwrapped.control_dt_s)
    return ResidualPolicy(env, model, reference, residual_config(meta))
