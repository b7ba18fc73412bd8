"""What a training run is: ``TrainConfig``, the YAML (RL Baselines3 Zoo's layout) it is read
from, the shipped files, and the [rl] extra's check."""
from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from waiter_env.env.protocols import require_extra
from waiter_env.errors import WaiterError
from waiter_env.scenario import PAPER_SCENARIO

from .path import PathConfig
from .residual import ResidualConfig

ALGORITHMS = ("ppo", "sac")
METHODS = ("residual", "path", "scratch")
ENV_IDS = {"scratch": "waiter_env:waiter_env/Waiter-v0", "residual": "planners.rl.residual:WaiterResidual-v0",
           "path": "planners.rl.path:WaiterPath-v0"}
CONTROLLER_METHODS = ("residual", "path")  # their env takes config= its own dataclass
RL_MODULES = ("torch", "stable_baselines3")  # the [rl] extra: pip install "waiter[rl]"
ASSETS = Path(__file__).resolve().parent.parent / "assets"
SHIPPED_POLICY = ASSETS / "path_ppo_waiter.zip"  # the from-scratch PPO on the path
SHIPPED_JERK_POLICY = ASSETS / "ppo_waiter.zip"  # the from-scratch PPO on Waiter-v0's jerk action
SHIPPED_RESIDUAL_POLICY = ASSETS / "residual_ppo_waiter.zip"  # trained where mu and the cups are told
SHIPPED_UNCERTAIN_RESIDUAL_POLICY = ASSETS / "residual_uncertain_ppo_waiter.zip"  # trained on the uncertain family
SHIPPED_HYPERPARAMS = ASSETS / "residual_ppo.yml"
SHIPPED_SCRATCH_HYPERPARAMS = ASSETS / "scratch_ppo.yml"
SHIPPED_PATH_HYPERPARAMS = ASSETS / "path_ppo.yml"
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
        method: "residual" (default), "path" (from scratch on WaiterPath-v0) or "scratch" (from
            scratch on Waiter-v0's jerk action).
        algo: "ppo" (default) or "sac".
        total_steps: environment steps over all workers.
        n_envs: SubprocVecEnv workers, one env each.
        seed: seeds the policy, the optimizer and worker i's env (seed + i).
        scenario: nominal scenario TOML path.
        net_arch: hidden layer sizes of the policy and value MLPs.
        learning_rate, n_steps (PPO rollout per worker), batch_size, n_epochs, gamma, gae_lambda,
            ent_coef, clip_range, log_std_init: SB3's PPO (SAC uses learning_rate, batch_size, gamma).
        use_sde, sde_sample_freq: PPO's generalized state-dependent exploration: the noise is a
            function of the policy's features, its matrix redrawn every sde_sample_freq steps (-1:
            once per rollout), so it holds over many steps. An action the controller filters (the
            residual's clock, with a pole at 4 rad/s) averages independent per-step noise away, and
            held noise explores what the filtered rate does.
        failure_penalty: "scratch": the training env's failure penalty (EnvConfig.reward); WaiterEnv's
            10 is less than a clumsy attempt costs in slip and limit penalties, 100 makes failing the
            worst choice. Evaluation uses the env's default reward.
        residual: "residual": the action ranges, worlds and training reward (ResidualConfig).
        path: "path": the action ranges, worlds and training reward (PathConfig).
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
    use_sde: bool = False
    sde_sample_freq: int = -1
    failure_penalty: float = 100.0
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    path: PathConfig = field(default_factory=PathConfig)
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
        if self.method in CONTROLLER_METHODS and self.algo != "ppo":
            raise TrainingError(f"the {self.method} method trains with ppo (sac: method 'scratch')")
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
        if not isinstance(self.use_sde, bool):
            raise TrainingError(f"use_sde must be true or false, got {self.use_sde!r}")
        if self.use_sde and self.algo != "ppo":
            raise TrainingError("use_sde is PPO's (gSDE), not the algorithm " + repr(self.algo))
        if not (self.sde_sample_freq == -1 or self.sde_sample_freq >= 1):
            raise TrainingError(f"sde_sample_freq must be -1 (once per rollout) or >= 1, got {self.sde_sample_freq}")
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


YAML_KEYS = {"n_timesteps": "total_steps", "n_envs": "n_envs", "n_steps": "n_steps", "batch_size": "batch_size",
             "n_epochs": "n_epochs", "gamma": "gamma", "gae_lambda": "gae_lambda", "learning_rate": "learning_rate",
             "ent_coef": "ent_coef", "clip_range": "clip_range", "seed": "seed", "algo": "algo",
             "use_sde": "use_sde", "sde_sample_freq": "sde_sample_freq"}
# the YAML's key: rl-zoo3's plain id (registered by importing waiter_env and planners) or the module form
YAML_ENV_IDS = {"waiter_env/Waiter-v0": "scratch", ENV_IDS["scratch"]: "scratch",
                "WaiterResidual-v0": "residual", ENV_IDS["residual"]: "residual",
                "planners.rl_residual:WaiterResidual-v0": "residual",  # the id before planners.rl was a package
                "WaiterPath-v0": "path", ENV_IDS["path"]: "path"}
SCRATCH_WRAPPER = "planners.rl.scratch_wrapper"


def config_from_hyperparams(path: str | Path, **overrides) -> TrainConfig:
    """A TrainConfig from a YAML in RL Baselines3 Zoo's layout (``planners/assets/*.yml``), the file
    ``python -m rl_zoo3.train -conf FILE`` reads too: one top-level key, the env id (it picks the
    method), with n_timesteps, n_envs, policy ("MlpPolicy"), normalize (false), n_steps,
    batch_size, n_epochs, gamma, gae_lambda, learning_rate, ent_coef, clip_range, use_sde,
    sde_sample_freq, policy_kwargs
    ("dict(log_std_init=.., net_arch=dict(pi=[..], vf=[..]))") and env_kwargs, the env's
    constructor arguments: ``config`` (ResidualConfig's fields) for WaiterResidual-v0, (PathConfig's)
    for WaiterPath-v0;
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
    if method in CONTROLLER_METHODS:
        try:
            values[method] = (ResidualConfig if method == "residual" else PathConfig).from_dict(dict(config))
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


