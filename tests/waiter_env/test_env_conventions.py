"""WaiterEnv as RL tooling takes it (issue 14): trying pays, success means a legal motion, Gymnasium's
conventions (bounded spaces, metadata, seeding, ids, time limit in seconds, no step after the end),
domain randomization as the bench's, and SB3's SubprocVecEnv from the env id."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import waiter_env
from waiter_env.checks import friction_overrun, motion_within_limits, outcome_checks
from waiter_env.env.randomization import RandomizeConfig, RandomizeError, World
from waiter_env.env.reward import RewardConfig, RewardConfigError, TerminationConfig, is_success
from waiter_env.env.waiter import EnvConfig, EnvError, ResetNeededError, WaiterEnv

NAIVE_T_S = 6.5  # waiter bench's naive slow motion on the paper's scenario (README: 6.51 s)


def play(env, policy, seed=0, options=None):
    """(return, last info, steps) of one episode."""
    obs, info = env.reset(seed=seed, options=options)
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(policy(obs))
        total, steps = total + r, steps + 1
        if term or trunc:
            return total, info, steps


def naive_policy(scenario, env):
    """The bench's naive motion: level tray, smooth constant-speed cruise over NAIVE_T_S."""
    from planners.bench import smooth_cruise
    from waiter_env.env.policies import PlannedTrajectoryPolicy
    from planners.toppra_baseline import LevelTrayPath, level_tray_trajectory

    model = scenario.robot_model()
    traj = level_tray_trajectory(scenario, model, LevelTrayPath(model, scenario.wrist_path()), NAIVE_T_S,
                                 smooth_cruise(NAIVE_T_S), {"method": "naive", "t_e": NAIVE_T_S})
    return PlannedTrajectoryPolicy(traj, env.control_dt_s, scenario=scenario)


# --- 1. trying must pay ---------------------------------------------------------------------
def test_quitting_at_once_scores_below_the_naive_slow_motion(scenario):
    env = WaiterEnv(scenario)
    try:
        naive = naive_policy(scenario, env)
        slow, info, _ = play(env, naive.act, options=naive.reset_options())
        assert info["is_success"], info["failure"]
        endings = {
            "back off the path": play(env, lambda o: np.array([-1.0, 0, 0, 0]))[:2],  # cannot: runs to the time limit
            "tilt the tray, slide the cups": play(env, lambda o: np.array([0.0, 0, 1.0, 0]))[:2],
            "stand still": play(env, lambda o: np.zeros(4))[:2],
            "rush to the end": play(env, lambda o: np.array([1.0, 0, 0, 0]))[:2],
        }
    finally:
        env.close()
    assert slow > 10.0
    for name, (ret, end) in endings.items():
        assert not end["is_success"] and ret < slow, name
    assert endings["back off the path"][1]["failure"] is None  # a time-out, not a way out
    # the docstring's bound: any non-success ends at <= 0.05 with the defaults
    cfg, term = RewardConfig(), TerminationConfig()
    bound = cfg.progress * (1 + term.path_margin) - min(cfg.failure_penalty, cfg.time_cost_per_s * 10.0)
    assert max(ret for ret, _ in endings.values()) <= bound + 1e-9 < slow
    assert cfg.worst_success_margin(term.path_margin, 10.0) == pytest.approx(20.0 - bound)


# --- 3. success means the motion was legal ----------------------------------------------------
def test_success_needs_joint_velocities_and_torques_within_their_full_limits(scenario):
    assert motion_within_limits(1.0, 0) and not motion_within_limits(1.0001, 0) and not motion_within_limits(0.5, 1)
    assert friction_overrun(1.01) and not friction_overrun(1.0)
    assert not is_success(TerminationConfig(), 1.0, np.zeros(4), np.zeros(4), np.zeros(6), np.zeros(4), legal=False)
    checks = outcome_checks([0.0], [False], np.zeros((3, 6)), -np.ones(6), np.ones(6), 0,
                            qd=np.array([[0.0] * 5 + [2.0]]), qd_max_rad_s=np.ones(6))
    assert not checks["joint_velocity"]["ok"] and checks["joint_velocity"]["value"] == 2.0
    env = WaiterEnv(scenario)
    try:
        naive = naive_policy(scenario, env)
        _, fine, _ = play(env, naive.act, options=naive.reset_options())
        env.qd_max_rad_s = env.qd_max_rad_s * 0.1  # the same motion, judged against lower velocity limits
        _, fast, steps = play(env, naive.act, options=naive.reset_options())
    finally:
        env.close()
    assert fine["is_success"] and fine["limits_ok"] and fine["episode_max_ratios"]["qd"] <= 1.0
    assert fast["episode_max_ratios"]["qd"] > 1.0 and not fast["limits_ok"]
    assert not fast["is_success"] and fast["failure"] is None and steps == 1000  # at rest at s = 1, but not a success
    for info in (fine, fast):
        assert info["friction_overrun"] == (info["episode_max_ratios"]["stick"] > 1.0)


# --- 4. Gymnasium conventions -----------------------------------------------------------------
@pytest.mark.parametrize("env_id", waiter_env.ENV_IDS)
def test_every_id_passes_the_checkers_with_a_bounded_observation_space(env_id):
    env = gym.make(env_id)
    try:
        space = env.observation_space
        assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            gym_check_env(env.unwrapped, skip_render_check=True)  # includes seeded reset determinism
        assert not [w for w in caught if "inf" in str(w.message).lower()], [str(w.message) for w in caught]
        sb3_check_env(env.unwrapped, warn=True)
        obs, info = env.reset(seed=1)
        assert "is_success" in info and "success" not in info
        for _ in range(60):  # random actions end episodes violently: the observation stays in the box
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            assert space.contains(obs)
            if term or trunc:
                obs, _ = env.reset()
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ["waiter_env/Waiter-v0", "waiter_env/Waiter-torque-v0"])
def test_a_seeded_reset_steps_alike_whatever_ran_before(env_id):
    """Gymnasium's step determinism after a history: reset(seed) and one sampled action, twice per
    seed, seed after seed on one env. The plant restores its saved state at a reset; before the
    saved state held the start's contact manifolds, the last episode's cached contact points and
    their warm-start impulses carried into the next step (torque mode, seed 9 here)."""
    env = gym.make(env_id)
    try:
        for seed in range(12):
            env.action_space.seed(seed)
            action = env.action_space.sample()
            first, second = [], []
            for out in (first, second):
                env.reset(seed=seed)
                out.append(env.step(action)[0].copy())
            assert np.array_equal(first[0], second[0]), f"seed {seed}"
    finally:
        env.close()


def test_metadata_agree_and_follow_the_control_step(scenario):
    env = WaiterEnv(scenario)
    slow = WaiterEnv(scenario, config=EnvConfig(control_dt_s=0.02))
    try:
        assert env.metadata["render_fps"] == WaiterEnv.metadata["render_fps"] == 100
        assert slow.metadata["render_fps"] == 50
    finally:
        env.close()
        slow.close()


def rollout(env, seed, n=15, options=None):
    obs, info = env.reset(seed=seed, options=options)
    out = [obs]
    for k in range(n):
        obs, r, term, trunc, info = env.step(np.array([0.4, 0.1 * np.sin(k), 0.0, -0.1]))
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return np.concatenate(out), info


@pytest.mark.parametrize("env_id", [waiter_env.ENV_ID, waiter_env.RANDOMIZED_ENV_ID])
def test_the_seed_decides_the_episode(env_id):
    env = gym.make(env_id)
    try:
        a7, w7 = rollout(env, 7)
        a8, w8 = rollout(env, 8)
        b7, v7 = rollout(env, 7)
    finally:
        env.close()
    assert np.array_equal(a7, b7) and w7["world"] == v7["world"]
    assert not np.array_equal(a7[:len(a8)], a8[:len(a7)])
    if env_id == waiter_env.RANDOMIZED_ENV_ID:
        assert w7["world"] != w8["world"] and w7["world"]["truth_seed"] is not None


def test_randomization_draws_the_benchs_worlds_and_the_plant_simulates_them(scenario):
    from planners.bench import BenchConfig, draw_variants

    bench = draw_variants(BenchConfig(episodes=3, seed=5, families=("randomized",)), scenario)
    rng = np.random.default_rng(5)
    for v in bench:
        w = RandomizeConfig().draw(rng, scenario.cups.count)
        assert (w.mu_factor, w.truth_seed, w.mass_factor) == (v.mu_factor, v.truth_seed, v.payload_factor)
        assert np.array_equal(w.cup_shift_m, v.cup_shift_m)
    env = WaiterEnv(scenario, config=EnvConfig(randomize=RandomizeConfig()))
    try:
        _, info = env.reset(seed=3)
        world = World.from_option(info["world"])
        plant = env.backend.plant
        cup_link = plant.cups.links[0]
        mu = plant.client.getDynamicsInfo(plant.robot_id, cup_link)[1]
        assert mu == pytest.approx(scenario.cups.mu * world.mu_factor)
        assert env.mu == pytest.approx(scenario.cups.mu * world.mu_factor)
        shifted = np.asarray(scenario.cups.positions_m)[:, :2] + np.asarray(world.cup_shift_m)
        assert np.allclose(plant.cups.start_E[:, :2], shifted) and np.allclose(env.cups_start_E[:, :2], shifted)
        assert plant.scenario.cups.mass_kg == pytest.approx(scenario.cups.mass_kg * world.mass_factor)
        paper_truth = scenario.truth.friction(scenario.friction.joint_friction)
        assert not np.allclose(plant.friction.coulomb_nm, paper_truth.coulomb_nm)  # another true robot
        # the stick ratios' cup points follow the world (eq. 19 at the shifted points)
        cup_B = env.model.cup_positions(env.q_start)
        R, o = env.model.tray_pose(env.q_start)
        assert np.allclose((cup_B - o) @ R, env.cups_start_E, atol=1e-12)
        obs, info = env.reset(seed=3, options={"world": "nominal"})
        assert info["world"] == World().to_dict() and env.mu == scenario.cups.mu
        assert plant.client.getDynamicsInfo(plant.robot_id, cup_link)[1] == scenario.cups.mu
        assert np.abs(obs[env.obs_slices()["cups"]]).max() < 1e-6
        _, info = env.reset(options={"world": {"mu_factor": 0.5}})
        assert env.mu == pytest.approx(0.5 * scenario.cups.mu) and info["world"]["truth_seed"] is None
        with pytest.raises(RandomizeError, match="unknown field 'mu'"):
            env.reset(options={"world": {"mu": 0.3}})
        with pytest.raises(RandomizeError, match="off the tray"):
            env.reset(options={"world": {"cup_shift_m": [[0.5, 0.0]] * 4}})
    finally:
        env.close()


@pytest.mark.parametrize("control_dt_s, steps", [(0.01, 20), (0.02, 10)])
def test_time_limit_in_seconds_and_no_step_after_the_end(scenario, control_dt_s, steps):
    env = WaiterEnv(scenario, config=EnvConfig(control_dt_s=control_dt_s, max_episode_s=0.2))
    try:
        with pytest.raises(ResetNeededError, match="reset"):
            env.step(np.zeros(4))
        env.reset(seed=0)
        for k in range(steps):
            obs, r, term, trunc, info = env.step(np.zeros(4))
            assert not term and trunc == (k == steps - 1)
        assert info["t_s"] == pytest.approx(0.2)
        with pytest.raises(ResetNeededError, match=r"time limit\) at t = 0.20 s"):
            env.step(np.zeros(4))
        env.reset(seed=0)
        for _ in range(100):
            *_, term, trunc, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))
            if term:
                break
        with pytest.raises(ResetNeededError, match="cup"):
            env.step(np.zeros(4))
        env.reset()
        env.step(np.zeros(4))  # a reset makes it steppable again
    finally:
        env.close()


def test_configs_are_validated_where_built(scenario):
    with pytest.raises(EnvError, match="max_episode_s must be a positive number of seconds, got -1"):
        EnvConfig(max_episode_s=-1)
    with pytest.raises(EnvError, match="torque_offset 'spring' is unknown"):
        EnvConfig(torque_offset="spring")
    with pytest.raises(EnvError, match="EnvConfig has no field 'dt'"):
        EnvConfig.from_dict({"dt": 0.01})
    with pytest.raises(RandomizeError, match=r"mu_spread must be in \[0, 1\), got 1.5"):
        EnvConfig(randomize={"mu_spread": 1.5})
    with pytest.raises(RewardConfigError, match="RewardConfig.failure_penalty must be a finite number >= 0, got -1"):
        RewardConfig(failure_penalty=-1)
    with pytest.raises(RandomizeError, match="cup_shift_m = 0.1 m moves a cup off the tray"):
        WaiterEnv(scenario, config=EnvConfig(randomize=RandomizeConfig(cup_shift_m=0.1)))
    assert EnvConfig(randomize={}).randomize == RandomizeConfig()
    env = WaiterEnv(scenario)
    try:
        with pytest.raises(EnvError, match="unknown reset option 'wrist0'"):
            env.reset(options={"wrist0": [0, 0, 0]})
    finally:
        env.close()


# --- 5. SB3 takes the env from its id ----------------------------------------------------------
def test_sb3_subproc_vec_env_with_forkserver_from_the_module_id():
    """Fresh forkserver workers import waiter_env because the id names it ("module:id")."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = make_vec_env("waiter_env:" + waiter_env.ENV_ID, n_envs=2, seed=3, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "forkserver"})
    try:
        obs = venv.reset()
        assert obs.shape == (2, venv.observation_space.shape[0])
        for _ in range(3):
            obs, rewards, dones, infos = venv.step(np.tile([0.2, 0.0, 0.0, 0.0], (2, 1)).astype(np.float32))
        assert rewards.shape == (2,) and not dones.any() and all("is_success" in i for i in infos)
        assert not np.array_equal(obs[0], obs[1])  # seeds 3 and 4: different start noise
    finally:
        venv.close()


# --- 6. Gymnasium's own wrappers ----------------------------------------------------------------
@pytest.mark.parametrize("env_id", waiter_env.ENV_IDS)
def test_gymnasiums_time_wrappers_read_the_ids_step_limit(env_id):
    """The ids register max_episode_steps, so gym.make adds TimeLimit, and TimeAwareObservation
    (which needs the limit) steps and counts time as the env does."""
    env = gym.wrappers.TimeAwareObservation(gym.make(env_id, max_episode_steps=3))
    try:
        assert env.spec.max_episode_steps == 3 and gym.make(env_id).spec.max_episode_steps == 1000
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs) and obs[-1] == 0
        for k in range(3):
            obs, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape, np.float32))
            assert obs[-1] == k + 1 and not term and trunc == (k == 2)  # truncated by TimeLimit's 3 steps
        env = gym.wrappers.NormalizeObservation(gym.wrappers.RecordEpisodeStatistics(env))
        env.reset(seed=1)
        env.step(np.zeros(env.action_space.shape, np.float32))
    finally:
        env.close()


def test_an_async_vector_env_from_the_id():
    venv = gym.make_vec(waiter_env.ENV_ID, num_envs=2, vectorization_mode="async")
    try:
        obs, _ = venv.reset(seed=5)
        obs, rewards, term, trunc, _ = venv.step(np.zeros((2, 4), np.float32))
        assert obs.shape[0] == 2 and not (term.any() or trunc.any()) and not np.array_equal(obs[0], obs[1])
    finally:
        venv.close()


def test_an_env_collected_unclosed_leaves_no_resource_warning(scenario):
    import gc

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(waiter_env.ENV_ID)
        env.reset(seed=0)
        folder = env.unwrapped.backend.plant._urdf_file.parent
        del env
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], [str(w.message) for w in caught]
    assert not folder.exists()  # the plant's temporary URDF folder went with it
