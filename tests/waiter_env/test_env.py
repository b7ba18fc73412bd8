"""WaiterEnv: API checks, determinism, termination, and the paper's plan played as a policy."""
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import waiter_env
from waiter_env.env.waiter import STICK_RATIO_CAP, EnvConfig, EnvError, WaiterEnv
from waiter_env.errors import BackendError
from waiter_env.plant.simulation import MeasurementNoise
from waiter_env.robot.model import stick_ratios
from waiter_env.env.protocols import Policy, StepBlock
from waiter_env.trajectory import propagate



@pytest.fixture(params=["jerk", "torque"])
def action_mode(request):
    return request.param


@pytest.mark.parametrize("env_id, mode", [(waiter_env.ENV_ID, "jerk"), (waiter_env.TORQUE_ENV_ID, "torque"),
                                          (waiter_env.RANDOMIZED_ENV_ID, "jerk")])
def test_registered_ids_with_a_time_limit_in_seconds(env_id, mode):
    env = gym.make(env_id)
    try:
        assert isinstance(env.unwrapped, WaiterEnv) and env.unwrapped.action_mode == mode
        assert env.unwrapped.max_episode_steps == 1000 == waiter_env.MAX_EPISODE_STEPS  # 10 s at 10 ms
        assert (env.unwrapped.config.randomize is not None) == (env_id == waiter_env.RANDOMIZED_ENV_ID)
    finally:
        env.close()


def test_gymnasium_and_sb3_checkers_pass(action_mode):
    env = gym.make(waiter_env.ENV_ID, action_mode=action_mode, render_mode="rgb_array")
    try:
        gym_check_env(env.unwrapped)  # includes render() in rgb_array mode
        sb3_check_env(env.unwrapped, warn=False)
        frame = env.unwrapped.render()
        assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8 and frame.std() > 5
    finally:
        env.close()


def test_observation_layout_at_the_start(scenario):
    env = WaiterEnv(scenario)
    try:
        obs, info = env.reset(seed=0)
        sl = env.obs_slices()
        assert sum(s.stop - s.start for s in sl.values()) == obs.shape[0] == 3 + 9 + 12 + 8 + 1
        assert np.array_equal(obs[sl["path"]], [0.0, 0.0, 0.0])
        assert np.allclose(obs[sl["wrist"]][:3], obs[sl["joints"]][3:6])
        assert np.abs(obs[sl["cups"]]).max() < 1e-6 and obs[sl["time"]][0] == 0.0
        obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
        assert abs(obs[sl["time"]][0] - 0.01) < 1e-9
        assert np.isclose(obs[sl["path"]][2], 1000.0 * 0.01)  # s_ddot = jerk * dt
        assert np.isclose(obs[sl["path"]][0], 1000.0 * 0.01**3 / 6, rtol=1e-12)  # exact chain, eq. (22)
    finally:
        env.close()


def rollout(env, seed, steps, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions[:steps]:
        obs, r, term, trunc, info = env.step(a)
        out.append(np.concatenate([obs, [r, term], info["cup_slip_m"]]))
        if term:
            obs, _ = env.reset()
            out.append(obs)
    return np.concatenate(out)


def test_same_seed_same_rollout_for_200_steps(scenario, action_mode):
    """Start noise and measurement noise make the seed matter; two envs agree bit for bit."""
    config = EnvConfig(start_noise_rad=0.02)
    opts = {"noise": MeasurementNoise(q_std_rad=1e-5)}
    envs = [WaiterEnv(scenario, action_mode, config=config, backend_options=opts) for _ in range(2)]
    try:
        n_act = envs[0].action_space.shape[0]
        actions = 0.3 * np.random.default_rng(3).uniform(-1, 1, (200, n_act))
        if action_mode == "jerk":
            actions[:, 0] = np.abs(actions[:, 0])  # move forward along the path
        first, second = (rollout(e, 11, 200, actions) for e in envs)
        other = rollout(envs[0], 12, 5, actions)
    finally:
        for e in envs:
            e.close()
    assert np.array_equal(first, second)
    assert not np.array_equal(first[:len(other)], other)


def test_reset_after_an_episode_reproduces_the_seeded_start(scenario):
    env = WaiterEnv(scenario, config=EnvConfig(start_noise_rad=0.02))
    try:
        start, _ = env.reset(seed=5)
        first_step = env.step(np.full(4, 0.5))[0]
        for _ in range(60):
            *_, term, _, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))  # tilt the tray: cups slide
            if term:
                break
        assert term and info["failure"] is not None
        again, _ = env.reset(seed=5)
        assert np.array_equal(start, again)
        assert np.array_equal(first_step, env.step(np.full(4, 0.5))[0])
    finally:
        env.close()


def test_tilting_the_tray_fast_makes_the_cups_slip_and_fail(scenario):
    env = WaiterEnv(scenario)
    try:
        env.reset(seed=0)
        for _ in range(100):
            obs, r, term, trunc, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))
            if term:
                break
        assert term and not info["is_success"]
        assert "cup" in info["failure"] and max(info["cup_slip_m"]) > 0.01 or "fell" in info["failure"]
        assert info["reward_terms"]["terminal"] == -10.0 and r < -10.0
    finally:
        env.close()


def test_the_path_start_is_a_wall_backing_off_ends_nothing(scenario):
    """Full backward jerk for 50 steps: s stays 0 with s_dot, s_ddot >= 0, no failure, no cost
    beyond time (the old env ended the episode here, the cheapest way out; issue 14)."""
    env = WaiterEnv(scenario)
    try:
        env.reset(seed=0)
        for _ in range(50):
            obs, r, term, trunc, info = env.step(np.array([-1.0, 0.0, 0.0, 0.0]))
            path = obs[env.obs_slices()["path"]]
            assert not term and path[0] == 0.0 and path[1] >= 0.0 and path[2] >= 0.0
            assert info["reward_terms"]["progress"] == 0.0
    finally:
        env.close()


def test_torque_mode_zero_action_lets_the_arm_fall_and_gravity_offset_holds_it(scenario):
    results = {}
    for offset in ("none", "gravity"):
        env = WaiterEnv(scenario, "torque", config=EnvConfig(torque_offset=offset))
        try:
            obs, _ = env.reset(seed=0)
            q0 = obs[env.obs_slices()["joints"]][:6].copy()
            for _ in range(15):
                obs, _, term, _, _ = env.step(np.zeros(6))
                if term:  # the falling arm leaves the path
                    break
            results[offset] = np.abs(obs[env.obs_slices()["joints"]][:6] - q0).max()
            assert abs(obs[0]) < 0.05  # path state: the wrist near the path start, s ~ 0
        finally:
            env.close()
    assert results["none"] > 0.05 and results["gravity"] < 0.01


def test_path_projection_recovers_s_and_the_distance(scenario, rng):
    from waiter_env.env.path_state import PathProjector

    path = scenario.wrist_path()
    proj = PathProjector(path)
    for s in np.sort(rng.uniform(0.0, 1.0, 20)):  # a sweep along the path, as in an episode
        t = path.tangent(s)
        normal = np.cross(t, [0.0, 0.0, 1.0])
        normal /= np.linalg.norm(normal)
        s_found, dist = proj.project(path.position(s) + 0.03 * normal)
        assert abs(s_found - s) < 1e-5 and abs(dist - 0.03) < 1e-4
        assert abs(proj.rate(s_found, 0.7 * t) - 0.7) < 1e-2


@pytest.mark.parametrize("n_points", [5, 9])
def test_path_pieces_equal_the_spline(scenario, rng, n_points):
    from waiter_env.env.reference import PathPieces
    from waiter_env.robot.path import WristPath

    path = scenario.wrist_path() if n_points == 5 else WristPath(rng.normal(size=(n_points, 3)), 4)
    pieces = PathPieces(path)
    for s in np.linspace(0.0, 1.0, 97):
        for a, b in zip(pieces.kinematics(s, 0.7, -3.0), path.kinematics(s, 0.7, -3.0)):
            assert np.allclose(a, b, rtol=0, atol=1e-12)


def test_step_reference_equals_the_ik_at_every_sample(scenario, model, paper_plan):
    """The Hermite reference of env_reference against joint_trajectory at all 25 inner samples,
    over every control step of the paper's plan (its fastest, most curved motion)."""
    from waiter_env.env.waiter import chain_matrices
    from waiter_env.env.reference import BlockReference
    from waiter_env.trajectory import joint_trajectory, sample_chain

    plan = paper_plan
    path, dt, h = scenario.wrist_path(), scenario.plant.dt_s, 0.01
    inner = np.arange(25) * dt
    ref = BlockReference(model, path, inner, h)
    phi, gamma = chain_matrices(inner)
    worst = np.zeros(3)
    for t0 in np.arange(0.0, plan.t_e - h, h):
        x0 = sample_chain(plan.t_nodes, plan.x_nodes, plan.u, np.array([t0]))[0]
        k = np.searchsorted(plan.t_nodes, t0, side="right") - 1
        u = plan.u[k]  # one constant jerk over the step, as in the env
        xs = phi @ x0 + gamma @ u
        x_end = propagate(x0, u, h)
        fast = ref.joints(xs, x_end)
        exact = joint_trajectory(model, path, xs)
        worst = np.maximum(worst, [np.abs(a - b).max() for a, b in zip(fast, exact)])
    assert worst[0] < 1e-10 and worst[1] < 1e-7 and worst[2] < 1e-4, worst


def test_bad_arguments_are_clear_errors(scenario):
    with pytest.raises(EnvError, match="unknown action_mode 'velocity'"):
        WaiterEnv(scenario, "velocity")
    with pytest.raises(BackendError, match="unknown backend 'fpga'"):
        WaiterEnv(scenario, backend="fpga")
    with pytest.raises(EnvError, match="control_dt_s = 0.0101 s is not a whole number"):
        WaiterEnv(scenario, config=EnvConfig(control_dt_s=0.0101))
    env = WaiterEnv(scenario)
    try:
        env.reset(seed=0)
        with pytest.raises(EnvError, match="action must be 4 finite numbers"):
            env.step(np.array([np.nan, 0, 0, 0]))
    finally:
        env.close()


def test_the_env_stick_ratios_are_eq_18_capped_bit_for_bit(scenario, rng):
    """The env's stick ratios (on Python floats) are ``robot.model.stick_ratios`` capped at
    STICK_RATIO_CAP, bit for bit: for calm states, for accelerations that push the cups off
    the tray (f_z <= 0: the cap) and for ratios between."""
    env = WaiterEnv(scenario)
    try:
        coefficients = np.array(env._stick_coefficients)
        kinds = set()
        for scale in (0.1, 3.0, 30.0, 300.0):
            for _ in range(50):
                q = env.q_start + rng.normal(0.0, 0.3, 6)
                qd, qdd = rng.normal(0.0, scale, (2, 6))
                f = env.model.cup_specific_forces(q, qd, qdd)
                expected = np.minimum(stick_ratios(f, coefficients), STICK_RATIO_CAP)
                got = env._stick_ratios(q, qd, qdd)
                assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes()
                kinds.update("capped" if r == STICK_RATIO_CAP else "slides" if r > 1 else "sticks" for r in got)
        assert kinds == {"capped", "slides", "sticks"}
    finally:
        env.close()


def test_a_backend_block_in_the_old_layout_is_a_clear_error(scenario):
    """A third-party backend that still passes the (k, 6) saturated flags as StepBlock's fourth
    field (now the torque limits, from which ``saturated`` is derived) is told so."""
    tau = np.full((25, 6), 10.0)
    with pytest.raises(BackendError, match=r"tau_max_nm must be the \(6,\) torque limits N m, got shape \(25, 6\)"):
        StepBlock(tau, tau, tau, np.zeros((25, 6), bool))
    limits = np.array(scenario.limits.tau_max_nm, float)
    tau[3, 1] = -limits[1]
    block = StepBlock(tau, tau, tau, limits)
    assert np.array_equal(np.flatnonzero(block.saturated.any(axis=1)), [3]) and block.saturated_steps == 1


@pytest.mark.skipif(bool(os.environ.get("DISPLAY")), reason="checks the headless refusal")
def test_human_mode_without_display_is_refused(scenario):
    with pytest.raises(BackendError, match="needs a display"):
        WaiterEnv(scenario, render_mode="human")


def test_planned_trajectory_policy_succeeds_at_the_plans_t_e(scenario, paper_plan):
    """The paper's plan replayed by PlannedTrajectoryPolicy: success within one control step of t_e."""
    from waiter_env.env.policies import PlannedTrajectoryPolicy

    plan = paper_plan
    env = gym.make(waiter_env.ENV_ID)
    try:
        policy = PlannedTrajectoryPolicy(plan, env.unwrapped.control_dt_s)
        assert isinstance(policy, Policy)
        obs, _ = env.reset(seed=0, options=policy.reset_options())
        total, terms = 0.0, {}
        for _ in range(400):
            obs, r, term, trunc, info = env.step(policy.act(obs))
            total += r
            terms = {k: terms.get(k, 0.0) + v for k, v in info["reward_terms"].items()}
            if term or trunc:
                break
    finally:
        env.close()
    assert info["is_success"], info["failure"]
    assert info["limits_ok"]  # no joint velocity above its limit, no torque cut at its limit
    # the replay asks a little more friction than mu at its start (the plan holds 0.9 mu only at its nodes)
    assert info["friction_overrun"] == (info["episode_max_ratios"]["stick"] > 1.0)
    assert abs(info["t_s"] - plan.t_e) <= env.unwrapped.control_dt_s + 1e-9
    assert max(info["cup_slip_m"]) < 1e-3
    # the documented reward: 10 for the path, 10 for success, -1 per second, -1 per mm of slip
    assert abs(terms["progress"] - 10.0) < 10 * 1e-3 and terms["terminal"] == 10.0
    assert abs(terms["time"] + info["t_s"]) < 1e-6
    assert abs(terms["slip"] + sum(info["cup_slip_m"]) / 1e-3) < 0.5  # slip can also recede
    assert -0.5 < terms["limits"] <= 0.0 and abs(total - sum(terms.values())) < 1e-9
