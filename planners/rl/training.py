"""Training with stable-baselines3: the model, the callbacks (evaluation, checkpoints, tqdm), the
final evaluation, ``train.json`` and the learning curve."""
from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from waiter_env.atomic import atomic_path, write_json
from waiter_env.errors import WaiterError
from waiter_env.figures import new_figure, save_png
from waiter_env.scenario import load_scenario

from .config import TrainConfig, TrainingError, TrainResult, require_rl
from .envs import eval_env, vector_env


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
                    use_sde=config.use_sde, sde_sample_freq=config.sde_sample_freq,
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
    if config.method in ("residual", "path"):
        meta[f"{config.method}_config"] = asdict(getattr(config, config.method))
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
    name = {"residual": "residual_ppo_waiter", "path": "path_ppo_waiter"}.get(config.method, f"{config.algo}_waiter")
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


