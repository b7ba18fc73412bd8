"""RL: the shipped residual policy succeeds, the residual controller's physics, SB3 tooling (ids,
vectorized workers, Monitor/EvalCallback/CheckpointCallback, sidecars, YAML, predict, TensorBoard),
bad input, and learning (slow)."""
import json
import os
import subprocess
import sys
import tempfile

import gymnasium as gym
import numpy as np
import pytest

import waiter_env
from waiter_env.env.policies import PlannedTrajectoryPolicy
from planners.rl import (ENV_IDS, SHIPPED_HYPERPARAMS, SHIPPED_JERK_POLICY, SHIPPED_RESIDUAL_POLICY,
                         SHIPPED_SCRATCH_HYPERPARAMS, RLPolicy,
                         TrainConfig, TrainingError, build_model, config_from_hyperparams, evaluate, load_meta,
                         load_model, make_env, residual_policy, save_model, tensorboard_folder, train, vector_env)
from planners.rl.residual import ResidualConfig, ResidualController, ResidualReference, WaiterResidualEnv
from support import ROOT, error_line, waiter

PAPER_ENV = "waiter_env:waiter_env/Waiter-v0"
LEVEL = ResidualConfig(tilt_gain_rad=0.0, lambda_boost=0.0)  # the reference is TOPP-RA's motion
TILTED = ResidualConfig(lambda_boost=0.0)  # TOPP-RA's timing with the reference tilt


def run_policy(policy, env, seed, max_steps=1000, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    actions, total, steps, slip = [], 0.0, 0, 0.0
    while steps < max_steps:
        a = policy.act(obs)
        actions.append(a)
        obs, r, term, trunc, info = env.step(a)
        total, steps = total + r, steps + 1
        slip = max(slip, float(np.max(info["cup_slip_m"])))
        if term or trunc:
            break
    return np.array(actions), total, steps, info, slip


@pytest.fixture(scope="module")
def paper_reference():
    return ResidualReference(waiter_env.load_scenario())


# --- the shipped residual policy ------------------------------------------------------------
def test_shipped_residual_policy_succeeds_on_the_paper_scenario_faster_than_toppra(paper_reference):
    """The paper's world as the bench runs it (its [truth] plant, nominal feed-forward with the cups)."""
    assert SHIPPED_RESIDUAL_POLICY.stat().st_size < 1_000_000
    assert load_meta(SHIPPED_RESIDUAL_POLICY)["algo"] == "ppo"
    env = gym.make(PAPER_ENV)
    try:
        policy = residual_policy(env, paper_reference.known, trajectory=paper_reference.trajectory)
        actions, _, steps, info, slip = run_policy(policy, env, seed=0, options=policy.reset_options())
        toppra = PlannedTrajectoryPolicy(paper_reference.trajectory, env.unwrapped.control_dt_s,
                                         scenario=paper_reference.known)
        _, _, _, toppra_info, _ = run_policy(toppra, env, seed=0, options=toppra.reset_options())
    finally:
        env.close()
    assert info["is_success"], info["failure"]
    assert slip < 2e-3
    assert toppra_info["is_success"] and info["t_s"] < toppra_info["t_s"], (info["t_s"], toppra_info["t_s"])
    assert np.all(np.abs(actions) <= 1.0)


def test_policies_offer_sb3_predict(paper_reference):
    env = gym.make(PAPER_ENV)
    try:
        obs, _ = env.reset(seed=0)
        scratch = RLPolicy(env.unwrapped)
        action, state = scratch.predict(obs)
        assert state is None and np.array_equal(action, scratch.act(obs)) and action.shape == (4,)
        residual = residual_policy(env, paper_reference.known, trajectory=paper_reference.trajectory)
        action, state = residual.predict(obs)
        assert state is None and action.shape == (4,) and np.all(np.abs(action) <= 1.0)
    finally:
        env.close()


# --- the residual controller ----------------------------------------------------------------
def controller_rollout(reference, action_fn, steps, config=None):
    env = gym.make(PAPER_ENV)
    try:
        controller = ResidualController(reference, env.unwrapped.control_dt_s, config or LEVEL,
                                        env.unwrapped.obs_slices())
        obs, _ = env.reset(seed=0, options={"wrist0_rad": reference.wrist0})
        states, infos = [], []
        for _ in range(steps):
            obs, _, term, trunc, info = env.step(controller.command(action_fn(controller), obs))
            states.append(obs.copy())
            infos.append(info)
            if term or trunc:
                break
        return np.array(states), infos, controller, env.unwrapped.model
    finally:
        env.close()


def test_the_residual_reference_is_the_bench_toppra_motion(paper_reference):
    from planners.bench import Methods

    bench_traj = Methods._toppra(paper_reference.known)
    assert np.array_equal(bench_traj.t_nodes, paper_reference.trajectory.t_nodes)
    assert np.array_equal(bench_traj.x_nodes, paper_reference.trajectory.x_nodes)


def test_zero_residual_action_without_reference_tilt_replays_the_toppra_motion(paper_reference):
    states, infos, _, _ = controller_rollout(paper_reference, lambda c: np.zeros(3), 600)
    t = states[:, -1]
    ref = paper_reference.states(t)
    assert np.max(np.abs(states[:, 0] - ref[:, 0])) < 2e-3  # s(t) is TOPP-RA's
    assert np.max(np.abs(states[:, 3:6] - ref[:, 1:4])) < 5e-3  # the level-tray wrist
    assert infos[-1]["is_success"] and abs(t[-1] - paper_reference.t_e) < 0.4


def test_tilt_action_rotates_the_tray_about_its_own_x_axis_and_levels_it_at_the_end(paper_reference):
    # slowly (lambda = 0.65): a fixed tilt, wrong half of the time, leaves friction to spare
    states, infos, controller, model = controller_rollout(paper_reference, lambda c: np.array([-1.0, 0.4, 0.0]), 800)
    k = 100  # 1 s in: the tilt filter has settled, tau is far from the end
    q = states[k, 12:18]
    R, _ = model.tray_pose(q)
    level_q = np.concatenate([q[:3], paper_reference.level(states[k, 0])[0][3:]])
    R0, _ = model.tray_pose(level_q)
    rel = R0.T @ R  # the tray's rotation relative to the level tray, in E
    angle_x = np.arctan2(rel[2, 1], rel[2, 2])
    assert angle_x == pytest.approx(0.4 * ResidualConfig().theta_max_rad, abs=0.01)
    assert abs(np.arctan2(-rel[2, 0], np.hypot(rel[2, 1], rel[2, 2]))) < 0.01  # no tilt about y
    assert infos[-1]["is_success"], infos[-1]["failure"]  # the fade brought the tray level and to rest
    R_end, _ = model.tray_pose(states[-1, 12:18])
    assert R_end[2, 2] > np.cos(0.01)


def test_reference_tilt_leans_the_tray_toward_the_specific_force_and_lowers_the_stick_ratio(paper_reference):
    """The physics rule of the reference (ResidualConfig.tilt_gain_rad): same timing, less friction used."""
    level, level_infos, _, _ = controller_rollout(paper_reference, lambda c: np.zeros(3), 600)
    tilted, tilted_infos, _, _ = controller_rollout(paper_reference, lambda c: np.zeros(3), 600, TILTED)
    stick = [np.array([i["constraint_ratios"]["stick"].max() for i in infos[5:-5]])
             for infos in (level_infos, tilted_infos)]
    assert np.median(stick[1]) < 0.8 * np.median(stick[0]), (np.median(stick[0]), np.median(stick[1]))
    assert np.max(np.abs(tilted[:, 3:6] - level[:len(tilted), 3:6])) > 0.02  # it did tilt
    assert tilted_infos[-1]["is_success"] and abs(len(tilted) - len(level)) <= 5  # the same timing


def test_clock_rate_action_scales_the_reference_time(paper_reference):
    states, _, controller, _ = controller_rollout(paper_reference, lambda c: np.array([-0.5, 0.0, 0.0]), 200)
    assert len(states) == 200
    assert controller.lam == pytest.approx(1.0 - 0.5 * ResidualConfig().lambda_span, abs=0.01)
    assert controller.tau < 0.92 * 2.0  # the reference's clock ran slower than the env's
    assert states[-1, 0] == pytest.approx(paper_reference.states(controller.tau)[0, 0], abs=2e-3)


def test_residual_env_is_seeded_and_draws_randomized_worlds():
    def worlds(seed):
        env = WaiterResidualEnv(config=ResidualConfig(paper_probability=0.0, world_pool=2, new_world_probability=1.0))
        try:
            names = [env.reset(seed=seed)[1]["world"], env.reset()[1]["world"]]
            obs = env.reset()[0]
        finally:
            env.close()
        assert obs.shape == env.observation_space.shape and env.observation_space.contains(obs)
        return names

    first = worlds(5)
    assert worlds(5) == first and first[0] != first[1] and worlds(6)[0] != first[0]
    assert all(w.startswith("randomized") for w in first)


def test_residual_uncertain_family_hides_the_truth_and_plays_the_benchs_worlds():
    """The uncertain training family: the bench's draws and plant, the nominal reference whatever
    the world, and an observation that does not depend on the cups' hidden truth."""
    from planners.bench import BenchConfig, draw_variants
    from planners.bench.config import variant_scenarios
    from waiter_env.env.randomization import RandomizeError, World

    env = WaiterResidualEnv(config=ResidualConfig(families=("uncertain",)))
    try:
        names = [env.reset(seed=0)[1]["world"], env.reset()[1]["world"]]
        assert all(n.startswith("uncertain") for n in names) and names[0] != names[1]
        nominal, inner, plant = env.nominal, env.env.unwrapped, env.env.unwrapped.backend.plant
        assert env.controller.ref is env._paper[1] and env.controller.ref.known is nominal
        bench = draw_variants(BenchConfig(episodes=2, seed=5, families=("uncertain",)), nominal)
        rng = np.random.default_rng([5, 1])  # the generator of the bench's uncertain draws
        seen = []
        for v in bench:
            raw, _ = inner.reset(seed=3, options={"world": env._uncertain_world(rng),
                                                  "wrist0_rad": env.controller.ref.wrist0})
            true = variant_scenarios(nominal, v)[1]
            cups, told = plant.scenario.true_cups(), true.true_cups()
            assert (cups.mu, cups.mass_kg, cups.com_height) == (told.mu, told.mass_kg, told.com_height)
            assert np.array_equal(cups.positions_m, told.positions_m) and cups.mu != nominal.cups.mu
            assert np.array_equal(plant.scenario.truth.mass_factors, true.truth.mass_factors)
            assert inner.mu == nominal.cups.mu  # the env's stick ratios use the known mu
            env.controller.reset()
            seen.append((raw, env.controller.observation(raw),
                         plant.client.getDynamicsInfo(plant.robot_id, plant.cups.links[0])[1]))
        (raw_a, obs_a, mu_a), (raw_b, obs_b, mu_b) = seen
        cups = inner.obs_slices()["cups"]
        assert not np.allclose(raw_a[cups], raw_b[cups], atol=1e-4)  # the plant placed the cups elsewhere
        assert np.array_equal(obs_a, obs_b) and mu_a != pytest.approx(mu_b)  # and the controller cannot tell
    finally:
        env.close()
    with pytest.raises(RandomizeError, match="true_mu"):
        World(true_mu=-0.1).cup_truth()
    assert World.from_option(World(true_mu=0.3, com_height_factor=0.9).to_dict()) == World(
        true_mu=0.3, com_height_factor=0.9)
    with pytest.raises(ValueError, match="unknown world family 'uncertan'"):
        ResidualConfig(families=("uncertan",))


def test_the_training_stop_ends_an_episode_as_a_failure_when_a_cup_slips_past_it():
    """stop_slip_m: the first step whose largest slip exceeds it ends the episode with the failure
    penalty (and the reward of the same step without it differs by exactly that); off by default."""
    def play(cfg, steps=150):
        env = WaiterResidualEnv(config=cfg, families=("uncertain",))
        try:
            env.reset(seed=4)
            out = []
            for _ in range(steps):
                _, r, term, trunc, info = env.step(np.array([0.9, 0.0, 0.0], np.float32))  # the fastest clock
                out.append((r, float(np.max(info["cup_slip_m"])), term, info.get("failure")))
                if term or trunc:
                    break
            return out
        finally:
            env.close()

    stop = 20e-6
    free, stopped = play(ResidualConfig(families=("uncertain",))), play(ResidualConfig(stop_slip_m=stop))
    k = next(i for i, (_, slip, _, _) in enumerate(free) if slip > stop)  # the step the stop should catch
    assert not any(term for _, _, term, _ in free[:k + 1])  # without the stop the episode runs on
    assert len(stopped) == k + 1 and stopped[-1][2] and stopped[-1][3].startswith("training stop")
    assert [r for r, *_ in stopped[:k]] == pytest.approx([r for r, *_ in free[:k]], abs=1e-9)
    assert stopped[-1][0] == pytest.approx(free[k][0] - ResidualConfig().failure_penalty, abs=1e-9)
    with pytest.raises(ValueError, match="stop_slip_m must be > 0"):
        ResidualConfig(stop_slip_m=0.0)


# --- SB3 tooling ----------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["scratch", "residual"])
def test_module_form_ids_work_in_forkserver_subproc_workers(method):
    cfg = TrainConfig(method=method, n_envs=2)
    assert cfg.env_id == ENV_IDS[method] and ":" in cfg.env_id
    venv = vector_env(cfg)  # SB3's make_vec_env + SubprocVecEnv(start_method="forkserver")
    try:
        obs = venv.reset()
        obs2, rewards, dones, infos = venv.step(np.zeros((2,) + venv.action_space.shape, np.float32))
    finally:
        venv.close()
    assert obs.shape[0] == 2 and np.all(np.isfinite(obs2)) and rewards.shape == (2,)
    assert not np.array_equal(obs2[0], obs2[1]) or method == "scratch"  # seeds 0 and 1: other worlds


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two CPUs")
def test_pinned_workers_each_keep_a_cpu_of_their_own():
    cfg = TrainConfig(n_envs=2, pin_workers=True)
    venv = vector_env(cfg)
    try:
        cpus = [os.sched_getaffinity(p.pid) for p in venv.processes]
        venv.reset()  # the pinned workers still answer
    finally:
        venv.close()
    assert all(len(c) == 1 for c in cpus) and cpus[0] != cpus[1]
    assert cpus[0] | cpus[1] <= os.sched_getaffinity(0)


def test_training_writes_policy_sidecar_best_model_checkpoints_and_evaluations(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    cfg = TrainConfig(total_steps=128, n_envs=2, n_steps=32, batch_size=32, n_epochs=1, seed=1,
                      checkpoint_every=64, eval_every=64, eval_episodes=1, progress=False)
    result = train(cfg, tmp_path)
    assert result.model.num_timesteps == 128
    assert result.files["policy"] == tmp_path / "residual_ppo_waiter.zip"
    meta = load_meta(result.files["policy"])
    assert meta["algo"] == "ppo" and meta["method"] == "residual"
    assert ResidualConfig(**meta["residual_config"]) == cfg.residual
    assert load_model(result.files["policy"]).num_timesteps == 128
    assert (tmp_path / "best_model.zip").is_file() and load_meta(tmp_path / "best_model.zip")["algo"] == "ppo"
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [64, 128] and "successes" in evaluations.files  # is_success read
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["residual_ppo_128_steps.json", "residual_ppo_128_steps.zip",
                     "residual_ppo_64_steps.json", "residual_ppo_64_steps.zip"]
    train_meta = json.loads(result.files["meta"].read_text())
    assert train_meta["config"]["seed"] == 1 and train_meta["env_id"] == ENV_IDS["residual"]
    assert len(result.evaluation["success"]) == 1 and result.success_rate in (0.0, 1.0)
    assert result.files["curve"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.rglob("*.part*"))  # no temp file left behind
    assert not list((tmp_path / "tmp").glob("SB3-*"))  # nor SB3's default logger folder


def test_hyperparams_yaml_gives_the_shipped_config_and_flags_override():
    cfg = config_from_hyperparams(SHIPPED_HYPERPARAMS)
    assert cfg.method == "residual" and cfg.algo == "ppo" and isinstance(cfg.total_steps, int)
    assert cfg.net_arch == (64, 64) and cfg.log_std_init == -2.0 and cfg.n_envs == 2
    assert cfg.residual.theta_max_rad == 0.25
    # the shipped policy was trained with it (a field added since takes its default: stop_slip_m None)
    assert ResidualConfig(**load_meta(SHIPPED_RESIDUAL_POLICY)["residual_config"]) == cfg.residual
    assert config_from_hyperparams(SHIPPED_HYPERPARAMS, total_steps=1000, seed=None).total_steps == 1000


def test_gsde_from_the_yaml_holds_the_exploration_noise_for_sde_sample_freq_steps(tmp_path):
    """use_sde / sde_sample_freq reach SB3's PPO: with the noise matrix drawn once, the stochastic
    action's deviation from the mean is the same function of the state on every step, until the
    next draw."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    path = tmp_path / "hp.yml"
    path.write_text("WaiterResidual-v0:\n  use_sde: true\n  sde_sample_freq: 50\n")
    cfg = config_from_hyperparams(path)
    assert (cfg.use_sde, cfg.sde_sample_freq) == (True, 50) and not TrainConfig().use_sde
    model = build_model(cfg, DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    assert model.use_sde and model.sde_sample_freq == 50
    obs = np.array([[1.0, 0.0, 0.3]], np.float32)
    model.policy.reset_noise()
    held = [model.policy.predict(obs, deterministic=False)[0] for _ in range(3)]
    assert held[0] == pytest.approx(held[1]) and held[1] == pytest.approx(held[2])
    model.policy.reset_noise()
    assert model.policy.predict(obs, deterministic=False)[0] != pytest.approx(held[0])
    for bad, match in (({"sde_sample_freq": 0}, "sde_sample_freq must be -1"),
                       ({"use_sde": "yes"}, "use_sde must be true or false"),
                       ({"use_sde": True, "algo": "sac", "method": "scratch"}, "use_sde is PPO's")):
        with pytest.raises(TrainingError, match=match):
            TrainConfig(**bad)


def test_the_uncertain_residual_keeps_the_cups_where_its_reference_slides_one():
    """planners/assets/residual_uncertain_ppo_waiter.zip, from its YAML's config, the bench's
    rl-residual on the uncertain family by default, on a world of that family that no training or
    choice used (bench seed 2, world 1: mu 0.281, hidden): the reference (the action held at zero)
    slides a cup past the 1 mm limit, the policy carries it within it, slower."""
    from planners.bench import BenchConfig, draw_variants
    from planners.bench.episode import run_episode_spec
    from planners.bench.methods import Methods
    from planners.rl.config import ASSETS, SHIPPED_RESIDUAL_POLICY

    policy, yml = ASSETS / "residual_uncertain_ppo_waiter.zip", ASSETS / "residual_uncertain_ppo.yml"
    cfg = config_from_hyperparams(yml)
    assert ResidualConfig(**load_meta(policy)["residual_config"]) == cfg.residual and cfg.use_sde
    config = BenchConfig(episodes=2, seed=2, families=("uncertain",),
                         methods=("rl-residual", "rl-residual-reference"), progress=False)
    nominal = waiter_env.load_scenario()
    methods = Methods(config, nominal)
    assert methods.residual_path("uncertain") == policy
    assert methods.residual_path("paper") == methods.residual_path("randomized") == SHIPPED_RESIDUAL_POLICY
    told = str(SHIPPED_RESIDUAL_POLICY)  # --residual-policy serves every family
    assert Methods(BenchConfig(residual_policy=told), nominal).residual_path("uncertain") == told
    world = draw_variants(config, nominal)[1]
    assert world.true_mu < 0.29
    reference = run_episode_spec(config, nominal, world, "rl-residual-reference")
    learned = run_episode_spec(config, nominal, world, "rl-residual")
    assert not reference.success and reference.max_slip_m > 1e-3
    assert learned.success and learned.max_slip_m < 1e-3 and learned.t_e_s > 2.970


def test_the_scratch_yaml_gives_the_shipped_scratch_policys_config():
    cfg = config_from_hyperparams(SHIPPED_SCRATCH_HYPERPARAMS)
    assert cfg.method == load_meta(SHIPPED_JERK_POLICY)["method"] == "scratch"
    assert (cfg.total_steps, cfg.n_envs, cfg.failure_penalty, cfg.log_std_init) == (100_000, 2, 100.0, -2.0)


@pytest.mark.parametrize("text, match", [("a: 1\nb: 2\n", "one env id"),
                                         ("nope-v0:\n  n_envs: 2\n", "unknown env id"),
                                         ("waiter_env:waiter_env/Waiter-v0:\n"
                                          "  env_wrapper: planners.rl.scratch_wrapper\n  n_envs: 0\n",
                                          "n_envs must be >= 1"),
                                         ("waiter_env/Waiter-v0:\n  env_wrapper: planners.rl.scratch_wrapper\n"
                                          "  frobnicate: 1\n", "unsupported keys"),
                                         (ENV_IDS["residual"] + ":\n  env_kwargs: {config: {theta_max_rad: -1}}\n",
                                          "theta_max_rad must be > 0"),
                                         ("WaiterResidual-v0:\n  env_kwargs: {theta_max_rad: 0.2}\n",
                                          r"unsupported env_kwargs \['theta_max_rad'\]"),
                                         ("WaiterResidual-v0:\n  env_kwargs: {config: {theta: 0.2}}\n",
                                          "ResidualConfig has no field 'theta'"),
                                         ("WaiterResidual-v0:\n  normalize: true\n", "normalize: true"),
                                         ("waiter_env/Waiter-v0:\n  n_envs: 1\n", "env_wrapper must be "
                                          "planners.rl.scratch_wrapper"),
                                         ("waiter_env/Waiter-v0:\n  env_wrapper: planners.rl.scratch_wrapper\n"
                                          "  env_kwargs: {action_mode: torque}\n", "jerk action_mode")])
def test_bad_hyperparams_are_one_line_errors(tmp_path, text, match):
    path = tmp_path / "hp.yml"
    path.write_text(text)
    with pytest.raises(TrainingError, match=match):
        config_from_hyperparams(path)


def test_cli_train_reads_hyperparams_and_refuses_a_contradicting_method(tmp_path):
    out = waiter("train", "--hyperparams", str(SHIPPED_HYPERPARAMS), "--method", "scratch", "--out", str(tmp_path))
    assert out.returncode == 2 and "contradicts" in error_line(out)


def test_load_model_takes_the_algorithm_from_the_sidecar_and_never_guesses(tmp_path):
    from stable_baselines3 import SAC

    env = make_env()
    try:
        sac = SAC("MlpPolicy", env, learning_starts=0, seed=0, device="cpu")
    finally:
        env.close()
    path = save_model(sac, tmp_path / "policy.zip", {"algo": "sac", "method": "scratch"})
    assert isinstance(load_model(path), SAC)
    (tmp_path / "policy.json").write_text(json.dumps({"algo": "ppo", "method": "scratch"}))
    with pytest.raises(TrainingError, match="not a PPO policy"):  # no second try with SAC
        load_model(path)
    (tmp_path / "policy.json").unlink()
    with pytest.raises(TrainingError, match="no readable sidecar policy.json"):
        load_model(path)
    with pytest.raises(TrainingError, match="policy file not found"):
        load_model(tmp_path / "missing.zip")


def test_tensorboard_is_optional(tmp_path, capsys):
    try:
        import tensorboard  # noqa: F401
        assert tensorboard_folder(str(tmp_path)) == str(tmp_path)
    except ImportError:
        assert tensorboard_folder(str(tmp_path)) is None
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "tensorboard is not installed" in err[0]
    assert tensorboard_folder(None) is None


@pytest.mark.parametrize("changes, match", [({"total_steps": 0}, "total_steps must be >= 1, got 0"),
                                            ({"algo": "dqn"}, "unknown algorithm 'dqn'"),
                                            ({"method": "magic"}, "unknown method 'magic'"),
                                            ({"algo": "sac"}, "the residual method trains with ppo"),
                                            ({"gamma": 1.5}, "gamma must be in"),
                                            ({"checkpoint_every": -1}, "checkpoint_every must be >= 0")])
def test_bad_training_options_are_one_line_errors(changes, match):
    with pytest.raises(TrainingError, match=match):
        TrainConfig(**changes)


def test_cli_train_bad_input_exits_2_with_one_line(tmp_path):
    out = waiter("train", "--steps", "-5", "--out", str(tmp_path))
    assert out.returncode == 2
    assert "-5" in error_line(out)
    assert not list(tmp_path.iterdir())


def test_scaled_observation_of_the_scratch_method_is_of_order_one():
    env = make_env()
    try:
        obs, _ = env.reset(seed=0)
        raw = env.unwrapped._obs(env.unwrapped._state)
    finally:
        env.close()
    assert obs.dtype == np.float32 and obs.shape == raw.shape
    assert np.all(np.abs(obs) <= 4.0) and np.any(np.abs(raw) > 1.5)
    assert env.observation_space.contains(obs)


def test_shipped_scratch_policy_loads_and_acts_deterministically():
    assert SHIPPED_JERK_POLICY.stat().st_size < 1_000_000 and load_meta(SHIPPED_JERK_POLICY)["method"] == "scratch"
    env = gym.make(PAPER_ENV)
    try:
        policy = RLPolicy(env.unwrapped)
        actions, _, steps, info, _ = run_policy(policy, env, seed=3)
        again, _, _, _, _ = run_policy(policy, env, seed=3, max_steps=20)
    finally:
        env.close()
    assert np.all(np.abs(actions) <= 1.0) and np.array_equal(again, actions[:len(again)])


# --- learning and throughput (slow) ---------------------------------------------------------
def _evaluated_before_and_after_training(cfg: TrainConfig, episodes: int, out):
    """``evaluate`` of the untrained policy of ``cfg`` and of the policy ``train`` makes, same seeds."""
    venv = vector_env(cfg, n_envs=1)
    try:
        untrained = build_model(cfg, venv)
    finally:
        venv.close()
    before = evaluate(untrained, cfg, episodes, seed=100)
    return before, evaluate(train(cfg, out).model, cfg, episodes, seed=100)


@pytest.mark.slow
def test_a_short_residual_run_improves_the_return_over_the_untrained_policy(tmp_path):
    cfg = TrainConfig(total_steps=16_384, n_envs=2, n_steps=1024, seed=0, checkpoint_every=0, progress=False)
    before, after = _evaluated_before_and_after_training(cfg, 4, tmp_path)
    # the untrained policy is already its reference (every episode a success): the gain is small
    assert np.mean(after["return"]) > np.mean(before["return"]) + 0.25, (before, after)
    assert sum(after["success"]) >= sum(before["success"])


@pytest.mark.slow
def test_20k_steps_of_scratch_ppo_improve_the_mean_return_over_the_untrained_policy(tmp_path):
    cfg = TrainConfig(method="scratch", total_steps=20_000, n_envs=2, n_steps=512, log_std_init=-2.0, seed=0,
                      checkpoint_every=0, progress=False)
    before, after = _evaluated_before_and_after_training(cfg, 3, tmp_path)
    assert np.mean(after["return"]) > np.mean(before["return"]) + 5.0, (before, after)


@pytest.mark.slow
def test_throughput_benchmark_reports_steps_per_s_for_one_and_two_workers():
    cmd = [sys.executable, str(ROOT / "benchmarks" / "train.py"), "--steps", "2048", "--repeats", "1"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200)
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    assert out.returncode == (0 if figures["ratio"] >= 1.7 else 1), out.stderr[-2000:]  # it judges its target
    assert figures["steps_per_s_1"] > 0 and figures["steps_per_s_2"] > 0
    assert figures["ratio"] == pytest.approx(figures["steps_per_s_2"] / figures["steps_per_s_1"], rel=1e-2)
    assert figures["ratio"] > 1.2  # 1.7 needs two otherwise idle cores (benchmarks/train.py)
