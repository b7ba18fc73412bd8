"""Trained policies: the zip and its sidecar, loaded without guessing, as env policies."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from waiter_env.env.waiter import WaiterEnv

from .config import (ALGORITHMS, METHODS, SHIPPED_JERK_POLICY, SHIPPED_POLICY, SHIPPED_RESIDUAL_POLICY, TrainingError,
                     require_rl)
from .envs import observation_scale
from .residual import ResidualConfig
from .training import sidecar_path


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
    """Load the SB3 model of a policy zip (default: the shipped from-scratch path PPO) on the CPU, with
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
        model: an SB3 model, or a path to its zip (default: the shipped PPO on the jerk action).
        deterministic: act with the mean action.
    """

    def __init__(self, env: WaiterEnv, model=None, deterministic: bool = True):
        self.model = load_model(SHIPPED_JERK_POLICY if model is None else model) \
            if model is None or isinstance(model, (str, Path)) else model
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


def path_policy(env, known, path: str | Path | None = None, model=None):
    """The from-scratch path policy (``planners.rl.path.PathPolicy``) for one known world.

    Args:
        env: the WaiterEnv it acts in.
        known: the Scenario as the method knows it.
        path: the policy zip (default: the shipped path PPO); its sidecar gives the config.
        model: an already loaded model of ``path``; None plays the zero action (the reference).
    """
    from .path import PathPolicy

    path = Path(path) if path is not None else SHIPPED_POLICY
    meta = load_meta(path)
    if meta.get("method") != "path":
        raise TrainingError(f"{path}: a {meta.get('method')!r} policy, not a path one")
    return PathPolicy(env, model, known, meta.get("path_config", {}))


def residual_policy(env, known, path: str | Path | None = None, model=None, trajectory=None):
    """The residual policy (``planners.rl.residual.ResidualPolicy``) for one known world.

    Args:
        env: the WaiterEnv it acts in.
        known: the Scenario as the method knows it.
        path: the policy zip (default: the shipped residual PPO); its sidecar gives the config.
        model: an already loaded model of ``path``.
        trajectory: the known world's TOPP-RA reference (default: planned here).
    """
    from .residual import ResidualPolicy, ResidualReference

    path = Path(path) if path is not None else SHIPPED_RESIDUAL_POLICY
    meta = load_meta(path)
    if meta.get("method") != "residual":
        raise TrainingError(f"{path}: a {meta.get('method')!r} policy, not a residual one")
    model = model if model is not None else load_model(path)
    reference = ResidualReference(known, trajectory, control_dt_s=env.unwrapped.control_dt_s)
    return ResidualPolicy(env, model, reference, residual_config(meta))
