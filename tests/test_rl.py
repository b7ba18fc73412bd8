"""RL baseline: the shipped policy, training outputs, observation scaling, bad input, learning (slow)."""
import json

import gymnasium as gym
import numpy as np
import pytest
from test_cli_errors import error_line, waiter

import waiter_env
from planners.rl import (SHIPPED_POLICY, RLPolicy, TrainConfig, TrainingError, build_model, evaluate,
                         load_model, make_env, train, vector_env)


def run_policy(policy, env, seed, max_steps=400):
    obs, _ = env.reset(seed=seed)
    actions, total, steps = [], 0.0, 0
    while steps < max_steps:
        a = policy.act(obs)
        actions.append(a)
        obs, r, term, trunc, info = env.step(a)
        total, steps = total + r, steps + 1
        if term or trunc:
            break
    return np.array(actions), total, steps, info


def test_shipped_policy_is_small_loads_and_runs_in_waiter_env():
    assert SHIPPED_POLICY.is_file()
    assert SHIPPED_POLICY.stat().st_size < 1_000_000
    env = gym.make(waiter_env.ENV_ID)
    try:
        policy = RLPolicy(env.unwrapped)
        assert policy.model.policy.mlp_extractor is not None  # an SB3 MLP policy
        actions, total, steps, info = run_policy(policy, env, seed=3)
        again, _, _, _ = run_policy(policy, env, seed=3, max_steps=40)
    finally:
        env.close()
    assert actions.shape[1] == 4 and np.all(np.abs(actions) <= 1.0) and np.all(np.isfinite(actions))
    assert 1 <= steps <= 400 and np.isfinite(total)
    assert info["success"] or info["failure"] is not None or steps == 400
    assert np.array_equal(again, actions[:len(again)])  # seeded: the same actions again


def test_scaled_observation_is_of_order_one_at_the_start():
    env = make_env()
    try:
        obs, _ = env.reset(seed=0)
        raw = env.unwrapped._obs(env.unwrapped._state)
    finally:
        env.close()
    assert obs.dtype == np.float32 and obs.shape == raw.shape
    assert np.all(np.abs(obs) <= 4.0)  # angles / pi, rates / limits: order one
    assert np.any(np.abs(raw) > 1.5)  # while the raw observation holds angles near pi


def test_training_writes_policy_curve_checkpoints_atomically(tmp_path):
    cfg = TrainConfig(total_steps=128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, seed=1,
                      checkpoint_every=64, progress=False)
    result = train(cfg, tmp_path)
    assert result.model.num_timesteps == 128
    assert result.files["policy"].is_file() and load_model(result.files["policy"]).num_timesteps == 128
    assert result.files["curve"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads(result.files["meta"].read_text())
    assert meta["total_steps"] == 128 and meta["config"]["seed"] == 1
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["ppo_128.zip", "ppo_64.zip"]
    assert not list(tmp_path.rglob("*.part*"))  # no temp file left behind


@pytest.mark.parametrize("changes, match", [({"total_steps": 0}, "total_steps must be >= 1, got 0"),
                                            ({"algo": "dqn"}, "unknown algorithm 'dqn'"),
                                            ({"gamma": 1.5}, "gamma must be in"),
                                            ({"checkpoint_every": -1}, "checkpoint_every must be >= 0")])
def test_bad_training_options_are_one_line_errors(changes, match):
    with pytest.raises(TrainingError, match=match):
        TrainConfig(**changes).check()


def test_cli_train_bad_input_exits_2_with_one_line(tmp_path):
    out = waiter("train", "--steps", "-5", "--out", str(tmp_path))
    assert out.returncode == 2
    assert "-5" in error_line(out)
    assert not list(tmp_path.iterdir())


def test_not_a_policy_file_is_refused(tmp_path):
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(TrainingError, match="not a PPO or SAC policy"):
        load_model(bad)
    with pytest.raises(TrainingError, match="policy file not found"):
        load_model(tmp_path / "missing.zip")


@pytest.mark.slow
def test_20k_steps_of_ppo_improve_the_mean_return_over_the_untrained_policy(tmp_path):
    cfg = TrainConfig(total_steps=20_000, n_envs=2, n_steps=512, seed=0, checkpoint_every=0, progress=False)
    env = gym.make(waiter_env.ENV_ID)
    try:
        venv = vector_env(cfg.scenario, 1, cfg.seed)
        try:
            untrained = build_model(cfg, venv)
        finally:
            venv.close()
        before = evaluate(RLPolicy(env.unwrapped, untrained), env, 3, seed=100)
        result = train(cfg, tmp_path)
        after = evaluate(RLPolicy(env.unwrapped, result.model), env, 3, seed=100)
    finally:
        env.close()
    assert after.mean() > before.mean() + 5.0, (before, after)
    # the learning curve itself goes up: last 50 episodes against the first 50
    r = result.episode_returns
    assert r[-50:].mean() > r[:50].mean(), (r[:50].mean(), r[-50:].mean())


def test_sac_option_trains_and_its_policy_acts_in_the_env(tmp_path):
    from stable_baselines3 import SAC

    cfg = TrainConfig(algo="sac", total_steps=96, n_envs=2, batch_size=32, seed=2, checkpoint_every=0,
                      progress=False)
    result = train(cfg, tmp_path)
    model = load_model(result.files["policy"])
    assert isinstance(model, SAC) and model.num_timesteps >= 96
    env = gym.make(waiter_env.ENV_ID)
    try:
        actions, _, steps, _ = run_policy(RLPolicy(env.unwrapped, model), env, seed=0, max_steps=5)
    finally:
        env.close()
    assert actions.shape == (steps, 4) and np.all(np.abs(actions) <= 1.0)
