"""The planner-vs-RL benchmark: a tiny run on the paper's scenario, the randomized variants, the
naive motion, bad input."""
import csv
import json

import numpy as np
import pytest

import planners.bench as bench
import planners.bench.methods as bench_methods
from planners.bench import (METHODS, BenchConfig, BenchError, Variant, draw_variants,
                            one_math_thread, oracle_scenario, run_bench, run_episode_spec, smooth_cruise,
                            variant_scenarios)
from waiter_env.checks import SLIP_LIMIT_M
from planners.toppra_baseline import LevelTrayPath, level_tray_trajectory, plan_level_tray
from support import error_line, waiter


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    return run_bench(BenchConfig(episodes=1, families=("paper",), progress=False), out), out


def test_tiny_bench_has_all_four_rows_and_the_planner_succeeds(tiny_bench):
    report, out = tiny_bench
    with open(out / "bench.csv") as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert list(rows) == list(METHODS)
    assert float(rows["planner"]["success_rate"]) == 1.0
    md = (out / "bench.md").read_text()
    assert all(f"| {m} |" in md for m in METHODS)
    assert (out / "bench.png").read_bytes()[:4] == b"\x89PNG"


def test_the_residual_reference_row_plays_the_residual_controller_at_zero_action(tiny_bench, scenario, model):
    """rl-residual-reference: rl-residual's controller with the action held at zero, TOPP-RA's timing
    at the known mu made 10 % faster after the start (ResidualConfig.lambda_boost); the trained
    policy's row differs from it."""
    row = {r["method"]: r for r in tiny_bench[0].rows}
    reference, level_t_e = row["rl-residual-reference"], plan_level_tray(scenario, model).t_e
    assert reference["success_rate"] == 1.0
    assert level_t_e / 1.1 < reference["t_e_mean_s"] < level_t_e
    assert reference["t_e_mean_s"] != row["rl-residual"]["t_e_mean_s"]


def test_the_rl_rows_play_the_path_interface_and_the_trained_policy_is_faster_than_its_reference(tiny_bench):
    """rl-reference: WaiterPath-v0's zero action (the rest-to-rest clock at its 2.8 s, the tilt rule);
    rl: the shipped PPO on the same interface carries the cups in less time (planners.rl.path)."""
    row = {r["method"]: r for r in tiny_bench[0].rows}
    reference, trained = row["rl-reference"], row["rl"]
    assert reference["success_rate"] == 1.0 and 2.6 <= reference["t_e_mean_s"] <= 2.9
    assert trained["success_rate"] == 1.0 and trained["t_e_mean_s"] < reference["t_e_mean_s"] - 0.1


def test_time_optimal_beats_level_tray_beats_naive(tiny_bench):
    report, _ = tiny_bench
    row = {r["method"]: r for r in report.rows}
    assert row["naive"]["success_rate"] == 1.0 and row["toppra"]["success_rate"] == 1.0
    assert row["planner"]["t_e_mean_s"] < row["toppra"]["t_e_mean_s"] < row["naive"]["t_e_mean_s"]
    # the naive motion is the gentle one: far inside every limit, cups barely move
    assert row["naive"]["max_constraint_ratio"] < 0.7 and row["naive"]["max_slip_mm"] < 1.0
    assert row["planner"]["max_slip_mm"] < 1.0
    for r in report.rows:
        assert r["energy_mean_nm2s"] > 0


def test_randomized_variants_are_seeded_and_within_their_spreads(scenario):
    config = BenchConfig(episodes=5, families=("randomized",), seed=7)
    a, b = draw_variants(config, scenario), draw_variants(config, scenario)
    assert a == b and len(a) == 5 and len({v.mu_factor for v in a}) == 5
    for v in a:
        assert 0.85 <= v.mu_factor <= 1.15 and 0.9 <= v.payload_factor <= 1.1
        assert np.all(np.abs(v.cup_shift_m) <= 0.010)
    assert len({v.truth_seed for v in a}) == 5
    assert draw_variants(BenchConfig(episodes=5, families=("randomized",), seed=8), scenario) != a


def test_the_plant_gets_a_random_true_robot_the_planner_the_nominal_one(scenario):
    v = Variant("randomized", 0, mu_factor=0.9, cup_shift_m=((0.01, -0.01),) * 4, truth_seed=123,
                payload_factor=np.float64(0.95))  # a numpy float, as drawn
    known, true = variant_scenarios(scenario, v)
    assert known.cups.mu == pytest.approx(0.9 * scenario.cups.mu) and true.cups.mu == known.cups.mu
    assert np.allclose(np.asarray(known.cups.positions_m)[:, :2] - np.asarray(scenario.cups.positions_m)[:, :2],
                       [0.01, -0.01])
    assert known.cups.mass_kg == scenario.cups.mass_kg and true.cups.mass_kg == pytest.approx(0.95 * 0.15)
    assert np.array_equal(known.robot_model().standard_parameters(), true.robot_model().standard_parameters())
    drawn = scenario.with_random_truth(123).truth
    assert np.array_equal(true.truth.mass_factors, drawn.mass_factors)
    assert not np.array_equal(true.truth.mass_factors, known.truth.mass_factors)


def test_smooth_cruise_is_rest_to_rest_at_constant_speed():
    T = 4.0
    t = np.linspace(0.0, T, 40001)
    s, sd, sdd = smooth_cruise(T)(t)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0) and sd[0] == sd[-1] == 0.0
    assert np.allclose(np.gradient(s, t), sd, atol=1e-4) and np.allclose(np.gradient(sd, t), sdd, atol=1e-3)
    middle = (t > 1.0 + 1e-9) & (t < 3.0 - 1e-9)
    assert np.allclose(sd[middle], 1.0 / 3.0)
    assert np.max(np.abs(np.diff(sdd))) < 1e-3  # no acceleration jumps: the jerk is finite


def test_naive_motion_keeps_the_tray_level_and_the_cups_stuck(tiny_bench, scenario, model):
    level = LevelTrayPath(model, scenario.wrist_path())
    T, check = tiny_bench[0].meta["naive_duration_s"], tiny_bench[0].meta["naive_check"]
    assert check["stick_ratio_at_mu_low"] <= 0.5 and check["tau_ratio"] <= 0.5
    traj = level_tray_trajectory(scenario, model, level, T, smooth_cruise(T), {})
    assert traj.t_e == pytest.approx(T)
    normals = np.array([model.tray_pose(q)[0][:, 2] for q in traj.q[::50]])
    assert np.max(np.degrees(np.arccos(np.clip(normals[:, 2], -1, 1)))) < 0.1  # tray level
    assert np.allclose(traj.qd[-1], 0.0, atol=1e-6) and traj.states()[-1, 0] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("kwargs, match", [({"episodes": 0}, "--episodes must be >= 1, got 0"),
                                           ({"families": ("moon",)}, "unknown scenario family 'moon'"),
                                           ({"methods": ("magic",)}, "unknown method 'magic'"),
                                           ({"policy": "/no/such.zip"}, "policy file not found")])
def test_bad_bench_options_are_one_line_errors(kwargs, match):
    with pytest.raises(BenchError, match=match):
        BenchConfig(**kwargs).check()


def test_cli_bench_bad_input_exits_2_with_one_line(tmp_path):
    out = waiter("bench", "--episodes", "0", "--out", str(tmp_path))
    assert out.returncode == 2
    assert "--episodes must be >= 1, got 0" in error_line(out)
    assert not list(tmp_path.iterdir())


def test_every_episode_is_judged_by_the_shared_checks(tiny_bench):
    report, out = tiny_bench
    for e in report.episodes:
        if not e.checks:  # no motion at all (a method's planning failed)
            assert not e.success and e.failure.startswith("no motion")
            continue
        assert {"cup_slip", "cup_fell", "joint_limits", "torque_saturation", "joint_velocity"} <= set(e.checks)
        assert e.checks["cup_slip"]["limit"] == SLIP_LIMIT_M
        assert e.checks["cup_slip"]["value"] == pytest.approx(e.max_slip_m)
        if e.success:
            assert all(c["ok"] for c in e.checks.values()) and e.failure is None
        else:
            assert e.failure
        assert e.friction_overrun == (e.max_stick_ratio > 1.0)
    with open(out / "bench.csv") as fh:
        head = next(csv.reader(fh))
    assert {"friction_overrun_rate", "max_stick_ratio"} <= set(head)


def test_an_episode_depends_on_its_method_draw_and_seed_alone(scenario):
    """What lets `waiter bench --ray` give the serial table: neither the order of the episodes nor
    what the process ran before changes one."""
    config = BenchConfig(episodes=2, families=("randomized",), methods=("naive",), seed=5, progress=False)
    v0, v1 = draw_variants(config, scenario)
    strip = lambda e: {k: v for k, v in vars(e).items() if k != "wall_s"}
    first = run_episode_spec(config, scenario, v1, "naive")
    run_episode_spec(config, scenario, v0, "naive")
    bench_methods._WORKER.clear()  # a fresh process's cache
    assert strip(run_episode_spec(config, scenario, v1, "naive")) == strip(first)


@pytest.fixture
def compiles(tmp_path, monkeypatch):
    """The libraries each compile ran cc for, in an empty compile cache (tmp_path)."""
    import planners.ocp.nlp as ocp_nlp

    monkeypatch.setenv("WAITER_CACHE_DIR", str(tmp_path))
    counts = []
    real = ocp_nlp._compile

    def counted(cc, flags, jobs):
        counts.append(len(jobs))
        return real(cc, flags, jobs)

    monkeypatch.setattr(ocp_nlp, "_compile", counted)
    return counts


def test_a_worker_compiles_the_planner_once_for_all_its_randomized_draws(scenario, compiles):
    """The draws move the cups and change mu, which are parameters of the compiled OCP: two draws,
    two different plans, one transcription, one compile."""
    config = BenchConfig(episodes=2, families=("randomized",), methods=("planner",), seed=5, progress=False)
    methods = bench.Methods(config, scenario)
    plans = [methods._plan(variant_scenarios(scenario, v)[0]) for v in draw_variants(config, scenario)]
    assert plans[0].t_e != plans[1].t_e and methods.transcriptions.built == 1
    assert compiles == [3]  # constraints, Jacobian and Hessian, compiled together once


def test_the_driver_compiles_what_every_local_worker_needs(scenario, compiles, tmp_path):
    """While Ray starts, the driver compiles the planner's OCP into the shared cache; a worker
    planning any other draw of the family then loads those libraries and compiles nothing."""
    config = BenchConfig(episodes=3, families=("randomized",), methods=("planner",), seed=7, progress=False)
    variants = draw_variants(config, scenario)
    bench.compile_for_workers(config, scenario, variants)
    assert compiles == [3] and len(list(tmp_path.glob("*.so"))) == 3
    worker = bench.Methods(config, scenario)  # another process's, as far as the cache can tell
    worker.compile_planner(variant_scenarios(scenario, variants[-1])[0])
    assert compiles == [3, 0] and worker.transcriptions.built == 1


def test_one_math_thread_pins_and_restores_the_blas_threads():
    import casadi  # noqa: F401 (their BLAS builds loaded before counting)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info

    blas = lambda: [(lib["filepath"], lib["num_threads"]) for lib in threadpool_info() if lib["user_api"] == "blas"]
    before = blas()
    with one_math_thread():
        inside = blas()
        assert len(inside) == len(before) >= 2 and all(n == 1 for _, n in inside)
    assert blas() == before


def test_uncertain_worlds_are_hidden_from_every_method_but_the_oracle(scenario):
    config = BenchConfig(episodes=6, families=("randomized", "uncertain"), seed=3)
    variants = draw_variants(config, scenario)
    assert variants == draw_variants(config, scenario)
    # the randomized draws are the ones they were before the uncertain family existed
    assert [v for v in variants if v.family == "randomized"] == draw_variants(
        BenchConfig(episodes=6, families=("randomized",), seed=3), scenario)
    u = scenario.uncertainty
    for v in (v for v in variants if v.family == "uncertain"):
        assert u.mu_range(0.34)[0] <= v.true_mu <= u.mu_range(0.34)[1] and v.mu_factor == 1.0
        assert np.all(np.abs(v.cup_shift_m) <= u.position_box_m) and 0.7 <= v.payload_factor <= 1.3
        known, true = variant_scenarios(scenario, v)
        assert known.to_dict() == scenario.to_dict()  # the nominal scenario and its ranges, nothing else
        cups = true.true_cups()
        assert cups.mu == v.true_mu and cups.mass_kg == pytest.approx(0.15 * v.payload_factor)
        assert np.allclose(cups.positions_m[:, :2] - np.asarray(scenario.cups.positions_m)[:, :2], v.cup_shift_m)
        told = oracle_scenario(known, true)
        assert told.cups.mu == v.true_mu and np.allclose(told.cups.positions_m, cups.positions_m)
        assert told.uncertainty.is_empty and told.truth.to_dict() == scenario.truth.to_dict()


def test_uncertain_bench_rows_and_what_each_method_knew(tmp_path):
    methods = ("planner", "planner-robust", "oracle", "toppra")
    report = run_bench(BenchConfig(episodes=2, families=("uncertain",), methods=methods, progress=False), tmp_path)
    rows = {r["method"]: r for r in report.rows}
    assert rows["planner-robust"]["success_rate"] == 1.0 and rows["oracle"]["success_rate"] == 1.0
    assert rows["planner-robust"]["t_e_mean_s"] <= 1.10 * rows["oracle"]["t_e_mean_s"]
    assert rows["planner-robust"]["max_slip_mm"] < 1.0
    md = (tmp_path / "bench.md").read_text()
    assert "What the methods knew" in md and "`planner-robust`: the known scenario and its [uncertainty]" in md
    truth = json.loads((tmp_path / "variants" / "uncertain_000_truth.json").read_text())
    drawn = json.loads((tmp_path / "bench.json").read_text())["variants"][0]
    assert truth["cups"]["mu"] == drawn["true_mu"] and np.allclose(truth["cups"]["offsets_m"], drawn["cup_shift_m"])


def test_the_bench_help_names_every_method():
    assert ",".join(METHODS) in "".join(waiter("bench", "--help").stdout.split())  # argparse wraps at hyphens
