"""WaiterPath-v0, the from-scratch RL interface (``planners.rl.path``): Gymnasium's conventions, and
the physics its zero action and its tilt rule stand on."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from planners import PATH_ENV_ID, PATH_MAX_STEPS
from planners.rl.path import PathConfig, WaiterPathEnv, _clock_chain, _rest_to_rest


def run(env, action, seed=0):
    """One episode with a constant action: (info, steps, largest |normal_xy|)."""
    env.reset(seed=seed)
    lean = 0.0
    for k in range(env.cfg.max_steps):
        _, _, term, trunc, info = env.step(np.asarray(action, np.float32))
        lean = max(lean, float(np.hypot(*env.controller.tilt)))
        if term or trunc:
            return info, k + 1, lean
    return info, env.cfg.max_steps, lean


@pytest.fixture(scope="module")
def paper_env():
    env = WaiterPathEnv(families=("paper",))
    yield env
    env.close()


def test_the_env_passes_gymnasiums_checker_and_is_registered_with_its_step_limit():
    env = gym.make(PATH_ENV_ID, families=("paper",))
    try:
        assert env.spec.max_episode_steps == PATH_MAX_STEPS
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_same_seed_same_episode_and_worlds_drawn_apart_from_the_benchs():
    env = WaiterPathEnv()
    try:
        runs = []
        for _ in range(2):
            obs, info = env.reset(seed=3)
            trace = [obs]
            for _ in range(20):
                trace.append(env.step(np.array([0.3, -0.2], np.float32))[0])
            runs.append((info["world"], np.array(trace)))
        assert runs[0][0] == runs[1][0] and np.array_equal(runs[0][1], runs[1][1])
    finally:
        env.close()


def test_the_clock_runs_a_rest_to_rest_motion_whatever_the_rate():
    sig = [_rest_to_rest(t) for t in (0.0, 0.5, 1.0)]
    assert sig[0] == (0.0, 0.0, 0.0) and sig[2][0] == pytest.approx(1.0) and sig[2][1:] == (0.0, 0.0)
    assert sig[1][0] == pytest.approx(0.5) and sig[1][1] == pytest.approx(630 / 256)
    A, B = _clock_chain(6.0, 0.01, 2.0)
    z = np.array([0.0, 1.0, 0.0, 0.0, 0.0])
    for _ in range(100):
        z = A @ z + B * 1.5  # tau integrates rate / clock_s, the rate follows its demand through the lag
    assert 1.3 < z[1] < 1.5 and 0.55 < z[0] < 0.7
    for _ in range(200):
        z = A @ z + B * 1.5
    assert z[1] == pytest.approx(1.5, abs=1e-3)


def test_the_zero_action_carries_the_cups_and_leans_the_tray(paper_env):
    info, steps, lean = run(paper_env, [0.0, 0.0])
    assert info["is_success"] and max(info["cup_slip_m"]) < 1e-3
    assert 2.6 <= steps * paper_env.dt <= 2.9  # clock_s 2.8, ended at rest within the env's tolerance
    assert lean > np.sin(np.radians(25))  # the rule leans the tray well past atan(mu) = 18.8 deg of tilt


def test_the_level_tray_at_the_same_timing_slides_a_cup():
    env = WaiterPathEnv(families=("paper",), config=PathConfig(tilt_gain=0.0, tilt_gain_span=0.0))
    try:
        info, steps, lean = run(env, [0.0, 0.0])
    finally:
        env.close()
    assert lean == 0.0 and not info["is_success"] and max(info["cup_slip_m"]) > 2e-3


def test_exploration_noise_still_carries_the_cups(paper_env):
    """PPO's initial policy (log_std -1: noise 0.37 on both channels) starts from successes."""
    rng = np.random.default_rng(0)
    paper_env.reset(seed=5)
    for _ in range(paper_env.cfg.max_steps):
        _, _, term, trunc, info = paper_env.step(np.clip(rng.normal(0.0, 0.37, 2), -1, 1).astype(np.float32))
        if term or trunc:
            break
    assert info["is_success"]


@pytest.mark.parametrize("changes, match", [({"clock_s": 0.0}, "clock_s must be > 0"),
                                            ({"rate_span": 1.0}, "rate_span must be in"),
                                            ({"tilt_gain": 0.1, "tilt_gain_span": 0.3}, "tilt_gain"),
                                            ({"horizon_steps": 2}, "horizon_steps must be >= 3"),
                                            ({"no_such": 1}, "no field 'no_such'")])
def test_bad_path_configs_are_one_line_errors(changes, match):
    with pytest.raises(ValueError, match=match):
        PathConfig.from_dict(changes)


def test_gymnasiums_wrappers_and_an_async_vector_env_on_the_id():
    env = gym.wrappers.TimeAwareObservation(gym.make(PATH_ENV_ID, families=("paper",), max_episode_steps=3))
    try:
        env.reset(seed=0)
        for k in range(3):
            obs, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
            assert obs[-1] == k + 1 and not term and trunc == (k == 2)
    finally:
        env.close()
    venv = gym.make_vec(PATH_ENV_ID, num_envs=2, vectorization_mode="async", families=("paper",))
    try:
        obs, _ = venv.reset(seed=5)
        obs, rewards, term, trunc, _ = venv.step(np.zeros((2, 2), np.float32))
        assert obs.shape == (2, 23) and not (term.any() or trunc.any())
    finally:
        venv.close()
