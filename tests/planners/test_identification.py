"""Identification (Sect. 2.1): base parameters, optimized excitation, plant measurement, weighted
least squares and verification."""
import json
from dataclasses import replace

import numpy as np
import pytest

from planners.identification.base_parameters import find_base_parameters, random_states
from planners.identification.errors import IdentificationError
from planners.identification.estimation import weighted_least_squares
from planners.identification.excitation import (ConditionObjective, ExcitationConfig, ExcitationLimits,
                                                optimize_excitation, seeded_start)
from planners.identification.fourier import FourierTrajectory
from planners.identification.measurement import Measurement, MeasurementConfig, process, run_on_plant
from planners.identification.pipeline import fit
from planners.identification.regressor import stacked_regressor
from planners.identification.verification import verify
from waiter_env.atomic import write_json
from waiter_env.robot.identified import identified_model
from waiter_env.robot.truth import true_robot_model

SMALL = ExcitationConfig(n_objective=100, n_constraint=80, n_clearance=40, n_check=2000, max_iter=40)


@pytest.fixture(scope="module")
def base(model):
    return find_base_parameters(model)


@pytest.fixture(scope="module")
def limits(scenario, model):
    return ExcitationLimits.from_scenario(scenario, model, SMALL)


@pytest.fixture(scope="module")
def excitation(scenario, model, base, clearance, limits):
    return optimize_excitation(model, base, clearance, limits, scenario.limits.tau_max_nm, SMALL, seed=0,
                               progress=False)


@pytest.fixture(scope="module")
def true_model(scenario):
    return true_robot_model(scenario)


@pytest.fixture(scope="module")
def p_true(true_model, base):
    """The plant's robot (scenario [truth]) in base parameters."""
    return base.from_standard(true_model.standard_parameters())


def exact_samples(traj: FourierTrajectory, n: int):
    t = (np.arange(n) + 0.37) * traj.period_s / n
    return traj.evaluate(t)


# --- base parameters ----------------------------------------------------------------------------
def test_base_parameters_reproduce_every_standard_vector(model, base):
    """48 base parameters (36 inertial + 12 friction); Y pi = Theta_B (K pi) for ANY pi at fresh states."""
    assert base.n_base == 48
    assert base.rank_gap < 1e-10
    Y = stacked_regressor(model, *random_states(model, 40, seed=99))
    rng = np.random.default_rng(5)
    for _ in range(3):
        pi = rng.standard_normal(72) * 10
        full = Y @ pi
        assert np.abs(base.columns(Y) @ (base.base_map @ pi) - full).max() < 1e-9 * np.abs(full).max()


def test_identified_file_of_true_base_parameters_gives_the_plant_torques(scenario, true_model, base, p_true,
                                                                        tmp_path):
    """standard_equivalent of the true base parameters, loaded as the planner loads it, predicts
    the true robot's (plant.urdf + true friction) inverse dynamics."""
    nominal = scenario.robot_model(friction=False)
    pi = base.standard_equivalent(p_true, nominal.standard_parameters())
    write_json(tmp_path / "identified.json", {"standard_equivalent": pi})
    loaded = identified_model(nominal, tmp_path / "identified.json")
    for q, qd, qdd in zip(*random_states(true_model, 5, seed=3)):
        expect = true_model.inverse_dynamics(q, qd, qdd)
        assert np.allclose(loaded.inverse_dynamics(q, qd, qdd), expect, rtol=1e-9, atol=1e-9)


# --- exact recovery and bad data -----------------------------------------------------------------
def test_noise_free_data_recovers_the_true_base_parameters(scenario, model, base, true_model, p_true, excitation):
    """Exact torques of the true robot, regressor of the nominal kinematics: the fit finds the
    truth's base parameters, which the nominal model's are not."""
    q, qd, qdd = exact_samples(excitation.optimized, 600)
    tau = np.array([true_model.inverse_dynamics(*z) for z in zip(q, qd, qdd)])  # rnea + friction
    est = weighted_least_squares(base.columns(stacked_regressor(model, q, qd, qdd)), tau,
                                 scenario.limits.tau_max_nm)
    big = np.abs(p_true) > 1e-3
    assert np.all(np.abs(est.p_base - p_true)[big] <= 1e-6 * np.abs(p_true[big]))
    assert np.all(np.abs(est.p_base - p_true) <= 1e-6 * np.abs(p_true).max())
    p_nominal = base.from_standard(model.standard_parameters())
    assert np.abs(p_nominal - p_true).max() > 0.05 * np.abs(p_true).max()


def test_rank_deficient_data_is_refused(scenario, model, base, excitation):
    """Joint 6 held still: its friction columns vanish and the fit must refuse, not guess."""
    c = excitation.optimized.coefficients.copy()
    c[5, 1:] = 0.0
    q, qd, qdd = exact_samples(FourierTrajectory(excitation.optimized.w0_rad_s, c), 400)
    Y = base.columns(stacked_regressor(model, q, qd, qdd))
    tau = np.array([model.inverse_dynamics(*z) for z in zip(q, qd, qdd)])
    with pytest.raises(IdentificationError, match="rank-deficient"):
        weighted_least_squares(Y, tau, scenario.limits.tau_max_nm, base.definitions())


def test_too_short_data_is_refused(scenario, model, base, excitation):
    q, qd, qdd = exact_samples(excitation.optimized, 20)
    Y = base.columns(stacked_regressor(model, q, qd, qdd))
    tau = np.array([model.inverse_dynamics(*z) for z in zip(q, qd, qdd)])
    with pytest.raises(IdentificationError, match="too short: 20 samples"):
        weighted_least_squares(Y, tau, scenario.limits.tau_max_nm)
    n = 500  # 0.2 s at 400 us: shorter than the filter's edges
    meas = Measurement(np.arange(n) * 4e-4, np.zeros((n, 6)), np.zeros((n, 6)), 4e-4, np.zeros(6), 0)
    with pytest.raises(IdentificationError, match="too short"):
        process(meas, MeasurementConfig())


def test_non_finite_samples_are_refused(scenario):
    n = 5000
    q = np.tile(np.linspace(0, 1, n)[:, None], (1, 6))
    q[1234, 2] = np.nan
    meas = Measurement(np.arange(n) * 4e-4, q, np.zeros((n, 6)), 4e-4, np.zeros(6), 0)
    with pytest.raises(IdentificationError, match=r"measured q .*index \(1234, 2\)"):
        process(meas, MeasurementConfig())
    Y = np.ones((100, 6, 48))
    tau = np.zeros((100, 6))
    tau[7, 1] = np.inf
    with pytest.raises(IdentificationError, match=r"measured torque .*\(7, 1\)"):
        weighted_least_squares(Y, tau, scenario.limits.tau_max_nm)


# --- excitation --------------------------------------------------------------------------------
def test_condition_gradient_matches_finite_differences(scenario, model, base, clearance, limits):
    start = seeded_start(model, clearance, limits, SMALL, seed=3)
    obj = ConditionObjective(model, base, scenario.limits.tau_max_nm, SMALL.w0_rad_s, SMALL.n_harmonics, 60)
    x = start.coefficients.ravel()
    f, g = obj.value_and_grad(x)
    assert np.isclose(np.exp(f), obj.information_cond(x))
    d = np.random.default_rng(1).standard_normal(x.size)
    fd = (obj.value_and_grad(x + 1e-6 * d)[0] - obj.value_and_grad(x - 1e-6 * d)[0]) / 2e-6
    assert fd == pytest.approx(g @ d, rel=1e-4)


def test_optimized_excitation_is_better_conditioned_and_feasible(scenario, model, clearance, limits, excitation):
    """>= 10x lower cond than the seeded start; every limit kept and positive clearance on a grid
    20x finer than the optimization's, with the unshrunk bounds."""
    assert excitation.cond_start / excitation.cond_optimized >= 10.0
    traj = excitation.optimized
    t = np.linspace(0.0, traj.period_s, 20 * SMALL.n_constraint * 10 + 1)
    q, qd, qdd = traj.evaluate(t)
    assert np.all(q >= model.q_min_rad) and np.all(q <= model.q_max_rad)
    assert np.all(q >= limits.q_min_rad - 1e-9) and np.all(q <= limits.q_max_rad + 1e-9)
    assert np.all(np.abs(qd) <= limits.qd_max_rad_s) and np.all(np.abs(qd) <= scenario.limits.qd_max_rad_s)
    assert np.all(np.abs(qdd) <= limits.qdd_max_rad_s2)
    tau = np.array([model.inverse_dynamics(*z) for z in zip(q[::10], qd[::10], qdd[::10])])
    assert np.all(np.abs(tau) <= limits.tau_max_nm)
    assert clearance.distances(q[::8]).min() > 0.0
    assert np.allclose(traj.evaluate([0.0, traj.period_s])[1], 0.0, atol=1e-12)  # rest to rest


def test_clearance_sees_the_floor_and_skips_adjacent_links(clearance):
    names = {frozenset((clearance.link_names[a], clearance.link_names[b])) for a, b in clearance.self_pairs}
    assert frozenset(("link_1", "link_2")) not in names and frozenset(("base_link", "link_1")) not in names
    assert frozenset(("base_link", "tray")) in names
    assert clearance.distance(np.zeros(6)) > 0.2  # upright
    down = np.array([0.0, 2.3, 0.0, 0.0, 0.0, 0.0])  # the arm swung down through the floor
    assert clearance.distance(down) < 0.0
    assert clearance.pair_distances(down)["tray/floor"] < 0.0


# --- measurement on the plant, noise, verification ----------------------------------------------
def test_noisy_plant_identification_beats_nominal_model(scenario, model, base, clearance, limits, excitation,
                                                        p_true):
    """Default encoder quantization and torque noise, qd/qdd from the sampled q: on a second,
    different trajectory the RMS torque error is <= 3 % of Q_max on every joint and below the
    nominal model's (URDF and nominal friction), which the true plant is not."""
    mconf = MeasurementConfig(n_periods=1.0)
    assert mconf.noise is not None and mconf.noise.tau_std_frac > 0 and mconf.noise.encoder_resolution_rad > 0
    tau_max = scenario.limits.tau_max_nm
    raw = run_on_plant(scenario, excitation.optimized, mconf, seed=0, progress=False)
    assert raw.saturated_steps == 0
    assert np.abs(np.diff(raw.q_rad[:200], axis=0)).max() > 0  # the arm moves
    est = fit(model, base, process(raw, mconf), tau_max)
    friction = base.independent >= 60  # the 12 viscous and Coulomb coefficients are base parameters
    assert friction.sum() == 12
    assert np.all(np.abs(est.p_base[friction] / p_true[friction] - 1.0) < 0.03), est.p_base[friction]
    other = seeded_start(model, clearance, limits, SMALL, seed=1000)
    assert not np.allclose(other.coefficients, excitation.optimized.coefficients)
    data = process(run_on_plant(scenario, other, mconf, seed=1, progress=False), mconf)
    summary, _ = verify(model, base, est.p_base, model.standard_parameters(), data, tau_max)
    err, err_nom = np.array(summary["rel_rms_error"]), np.array(summary["rel_rms_error_nominal"])
    assert err.shape == (6,)
    assert np.all(err <= 0.03), err
    assert np.all(err < err_nom), (err, err_nom)


def test_optimization_and_simulation_show_progress(scenario, model, base, clearance, limits, capsys):
    tiny = replace(SMALL, max_iter=2)
    optimize_excitation(model, base, clearance, limits, scenario.limits.tau_max_nm, tiny, seed=0)
    traj = seeded_start(model, clearance, limits, tiny, seed=0)
    run_on_plant(scenario, traj, MeasurementConfig(n_periods=0.05), seed=0)
    err = capsys.readouterr().err
    assert "excitation (SLSQP)" in err and "step" in err


def test_cli_refuses_bad_settings_in_one_line(tmp_path, capsys):
    from waiter_cli import main

    assert main(["identify", "--periods", "-1", "--out", str(tmp_path)]) == 2
    assert main(["identify", "--w0", "0", "--out", str(tmp_path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and "n_periods" in lines[0] and "w0" in lines[1]
    assert not (tmp_path / "identified.json").exists()


@pytest.mark.slow
def test_waiter_identify_writes_the_model(tmp_path):
    from waiter_cli import main

    assert main(["identify", "--out", str(tmp_path), "--quiet"]) == 0
    doc = json.loads((tmp_path / "identified.json").read_text())
    err = doc["verification"]["rel_rms_error"]
    assert len(err) == 6 and all(isinstance(e, float) and e <= 0.03 for e in err)
    assert all(a < b for a, b in zip(err, doc["verification"]["rel_rms_error_nominal"]))
    assert doc["n_base"] == 48 and len(doc["standard_equivalent"]) == 72
    assert doc["excitation"]["cond_ratio"] >= 10 and doc["excitation"]["check_optimized"]["feasible"]
    assert (tmp_path / "identification.png").stat().st_size > 10_000


def test_cli_defaults_match_the_library_defaults():
    """The CLI states the defaults without importing PyBullet (whose banner would break the
    one-line errors of every other command); they must agree with the dataclasses."""
    from planners.identification import cli
    from waiter_env.plant.simulation import MeasurementNoise

    assert cli.DEFAULT_TAU_NOISE == MeasurementNoise().tau_std_frac
    assert cli.DEFAULT_CUTOFF_HZ == MeasurementConfig().cutoff_hz


def test_identify_recovers_a_seeded_truth(tmp_path):
    """`waiter identify --truth-seed`: a plant the model has never seen, recovered from its
    measurements: <= 1 % of Q_max RMS on every joint of the verification run, better than the
    nominal model everywhere; the base parameters that matter within 5 % of the truth's."""
    from waiter_cli import main
    from waiter_env.scenario import load_scenario

    assert main(["identify", "--out", str(tmp_path), "--periods", "1", "--truth-seed", "11", "--quiet"]) == 0
    doc = json.loads((tmp_path / "identified.json").read_text())
    v = doc["verification"]
    err, err_nom = np.array(v["rel_rms_error"]), np.array(v["rel_rms_error_nominal"])
    assert np.all(err <= 0.01) and np.all(err < err_nom), (err, err_nom)
    b = v["base_param_error"]
    assert len(b["significant"]) >= 10 and b["max_abs_rel_error_significant"] <= 0.05, b
    assert max(b["torque_rel_rms_error"]) <= 0.002
    drawn = load_scenario().with_random_truth(11).truth
    assert doc["truth"]["spec"]["mass_factors"] == pytest.approx(drawn.mass_factors.tolist())
    assert doc["base_param_rel_error"] == pytest.approx(b["rel_error"])
    assert (tmp_path / "plant.urdf").read_text().count("<link") >= 8


def test_identify_judges_its_verification(capsys):
    """`waiter identify` exits 1, naming the joint, when the model misses 1 % of Q_max or does no
    better than the nominal model."""
    from planners.identification.cli import judge

    assert judge([0.002] * 6, [0.01] * 6) == 0
    assert judge([0.002, 0.02, 0.002, 0.002, 0.002, 0.002], [0.03] * 6) == 1
    assert judge([0.002] * 5 + [0.004], [0.01] * 5 + [0.003]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and "joint 2" in lines[0] and "joint 6" in lines[1]
