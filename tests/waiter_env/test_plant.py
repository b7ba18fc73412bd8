"""The plant's physics: cups slide at atan(mu), rest still on a level tray, and runs repeat exactly."""
import numpy as np
import pytest

from waiter_env.errors import BackendError
from waiter_env.plant.backend import SimBackend
from waiter_env.plant.simulation import MeasurementNoise, Plant, PlantConfig, _matrix_from_quat, default_start
from support import hold_torque, tilted_pose


@pytest.mark.parametrize("axis_E,rotation", [([0.0, 1.0, 0.0], False), ([1.0, -1.0, 0.0], False),
                                             ([0.0, 1.0, 0.0], True)],
                         ids=["tray-axis", "diagonal", "tray-axis-rotating-cups"])
def test_cups_start_to_slide_at_atan_mu(scenario, model, axis_E, rotation):
    """Tilt the still tray slowly (2 deg/s from 15 deg); each cup slides within 1 deg of atan(mu)."""
    mu = scenario.cups.mu
    q_start = default_start(scenario)
    rate, first = np.radians(2.0), np.radians(15.0)
    plant = Plant(scenario, PlantConfig(cup_rotation=rotation), q0=tilted_pose(model, q_start, axis_E, first))
    onset = np.full(4, np.nan)
    start_E = plant.cup_positions_E()
    try:
        while plant.t_s < 4.5 and np.isnan(onset).any():
            angle = first + rate * plant.t_s
            q_ref = tilted_pose(model, q_start, axis_E, angle)
            qd_ref = (tilted_pose(model, q_start, axis_E, angle + 1e-6) - q_ref) / 1e-6 * rate
            plant.step(hold_torque(model, plant, q_ref, qd_ref))
            if plant.steps % 25 == 0:
                moved = np.linalg.norm(plant.cup_positions_E() - start_E, axis=1)
                onset[np.isnan(onset) & (moved > 5e-4)] = angle
    finally:
        plant.close()
    assert not np.isnan(onset).any(), "some cup never slid"
    assert np.all(np.abs(np.degrees(onset) - np.degrees(np.arctan(mu))) < 1.0), np.degrees(onset)


def test_nothing_but_the_tray_holds_a_cup(scenario, model):
    """On a tray held at 35 deg the cups' joints give way in every direction: each cup slides off
    the tray, drops below it and is reported as fallen."""
    q = tilted_pose(model, default_start(scenario), [0.0, 1.0, 0.0], np.radians(35.0))
    with Plant(scenario, q0=q) as plant:
        while plant.t_s < 1.5:
            plant.step(hold_torque(model, plant, q))
        below_tray = plant.cup_positions_E()[:, 2]
        assert plant.cup_fell().all()
    assert np.all(below_tray < -0.1), below_tray


@pytest.mark.parametrize("rotation", [False, True], ids=["upright", "rotating"])
def test_tall_cups_tip_only_when_they_may_rotate(scenario, model, rotation):
    """Cups 0.2 m tall and 0.02 m in radius tip past tan(theta) = r / (h / 2) = 0.2, i.e. 11.3
    deg, well before they slide: on a tray held at 15 deg, rotating cups fall over, upright ones
    (the default) stand."""
    tall = scenario.replace(cups__height_m=0.2, cups__radius_m=0.02,
                            cups__positions_m=scenario.cups.positions_m * [1, 1, 0] + [0, 0, 0.1])
    q = tilted_pose(model, default_start(tall), [0.0, 1.0, 0.0], np.radians(15.0))
    with Plant(tall, PlantConfig(cup_rotation=rotation), q0=q) as plant:
        while plant.t_s < 1.5:
            plant.step(hold_torque(model, plant, q))
        R_tray, _ = plant.tray_pose()
        axes = [_matrix_from_quat(plant.client.getLinkState(plant.robot_id, link)[5])[:, 2]
                for link in plant.cups.links]
    tilt_deg = np.degrees(np.arccos(np.clip([a @ R_tray[:, 2] for a in axes], -1.0, 1.0)))
    if rotation:
        assert np.all(tilt_deg > 45.0), tilt_deg
    else:
        assert np.all(tilt_deg < 0.01), tilt_deg


def test_cups_stay_put_on_a_level_tray_held_still(scenario, model):
    with Plant(scenario) as plant:
        q_ref = plant.q
        while plant.t_s < 2.0:
            plant.step(hold_torque(model, plant, q_ref))
        assert plant.cup_slip_m().max() < 1e-4


def loud_torques(g, rng, n: int, amp_nm: float = 150.0) -> list[np.ndarray]:
    """n torques (6,) around g with seeded noise of amp_nm on joints 1-3 (less on the wrist)."""
    return [g + amp_nm * rng.standard_normal(6) * np.array([1, 1, 1, 0.3, 0.3, 0.1]) for _ in range(n)]


def run_torques(plant, seed, taus):
    plant.reset(seed=seed)
    for tau in taus:
        plant.step(tau)
    return np.concatenate([plant.q, plant.qd, plant.cup_positions_E().ravel(), plant.measured_q(),
                           plant.measured_tau()])


def test_same_seed_same_torques_bit_identical(scenario, model, rng):
    config = PlantConfig(noise=MeasurementNoise(q_std_rad=1e-5))
    with Plant(scenario, config) as plant:
        q0 = plant.q
        g = model.gravity_torque(q0)
        taus = loud_torques(g, rng, 2500)
        first = run_torques(plant, 7, taus)
        second = run_torques(plant, 7, taus)
        moved = np.abs(plant.q - q0).max()
    assert moved > 1e-3  # the torques really moved the arm
    assert np.array_equal(first, second)


@pytest.mark.parametrize("rotation", [False, True], ids=["fixed-cups", "rotating-cups"])
def test_a_reset_after_a_run_moves_as_a_new_plant(scenario, model, rng, rotation):
    """After a loud run (the cups slide, and tilt and spin where they may rotate), a reset plant
    moves the arm and the cups bit-identically to a new plant."""
    g = model.gravity_torque(default_start(scenario))
    taus = loud_torques(g, rng, 1200)
    config = PlantConfig(cup_rotation=rotation)
    with Plant(scenario, config) as fresh:
        expected = run_torques(fresh, 3, taus)
    with Plant(scenario, config) as plant:
        run_torques(plant, 1, taus[::-1])
        assert np.abs(plant.cup_positions_E() - plant.cups.start_E).max() > 1e-4
        again = run_torques(plant, 3, taus)
    assert np.array_equal(expected, again)


def test_a_reset_after_cups_fell_to_the_floor_moves_as_a_new_plant(scenario, model, rng):
    """After a run that threw every cup onto the floor (new contacts, new broadphase pairs), a
    reset plant moves the arm and the cups bit-identically to a new plant, and its world holds
    the floor and one robot."""
    g = model.gravity_torque(default_start(scenario))
    taus = loud_torques(g, rng, 1500)
    with Plant(scenario) as fresh:
        expected = run_torques(fresh, 3, taus)
    with Plant(scenario) as plant:
        touched_floor = False
        for i in range(3000):
            plant.step(g + np.array([200.0, -300.0, 100.0, 50.0, 50.0, 50.0]))
            if i % 100 == 0:
                touched_floor |= bool(plant.client.getContactPoints(plant.robot_id, plant.floor_id))
        assert touched_floor and plant.cup_fell().all()
        again = run_torques(plant, 3, taus)
        assert plant.client.getNumBodies() == 2
    assert np.abs(expected[:6] - default_start(scenario)).max() > 1e-3 and np.array_equal(expected, again)


def test_a_reset_to_another_start_after_a_run_moves_as_a_new_plant(scenario, model, rng):
    """A reset restores the world as it was loaded and sets the joints: after a run that ends with
    the cups resting on the tray (live contacts), a reset to another start moves bit-identically
    to a new plant built there."""
    q_other = default_start(scenario) + np.array([0.05, -0.03, 0.02, 0.01, 0.0, -0.01])
    g = model.gravity_torque(q_other)
    taus = loud_torques(g, rng, 1000, 60.0)
    with Plant(scenario, q0=q_other) as fresh:
        expected = run_torques(fresh, 3, taus)
    with Plant(scenario) as plant:
        for tau in taus[:500]:
            plant.step(tau)
        cup_contacts = plant.client.getContactPoints(plant.robot_id, plant.robot_id)
        assert cup_contacts and not plant.cup_fell().any()
        plant.reset(q0=q_other)
        again = run_torques(plant, 3, taus)
    assert np.abs(expected[:6] - q_other).max() > 1e-3 and np.array_equal(expected, again)


def test_a_world_that_changes_only_mu_is_simulated_with_its_mu(scenario, model, rng):
    """``set_world`` with another mu alone (the URDF unchanged) takes effect at the next reset: the
    cups' friction is the new mu, and the plant moves as a new plant of that world."""
    slippery = scenario.replace(truth__mu=0.2)
    g = model.gravity_torque(default_start(scenario))
    taus = loud_torques(g, rng, 1500)
    with Plant(slippery) as fresh:
        expected = run_torques(fresh, 3, taus)
    with Plant(scenario) as plant:
        run_torques(plant, 3, taus)
        plant.set_world(slippery)
        again = run_torques(plant, 3, taus)
        mu = {plant.client.getDynamicsInfo(plant.robot_id, link)[1] for link in plant.cups.links}
    assert mu == {slippery.true_cups().mu} and slippery.true_cups().mu < scenario.true_cups().mu
    assert np.array_equal(expected, again)


def test_a_plant_without_visual_shapes_moves_bit_identically_and_will_not_render(scenario, model, rng):
    """Visual shapes only draw: a plant built without them (the env with no render_mode) resets
    faster and moves the arm and the cups exactly as one with them."""
    g = model.gravity_torque(default_start(scenario))
    taus = loud_torques(g, rng, 1500)
    runs = []
    for visual in (True, False):
        with Plant(scenario, PlantConfig(visual_shapes=visual)) as plant:
            runs.append(run_torques(plant, 3, taus))
            q_moved = np.abs(plant.q - plant.q0).max()
    assert q_moved > 1e-3 and np.array_equal(*runs)
    with Plant(scenario, PlantConfig(visual_shapes=False)) as plant:
        with pytest.raises(BackendError, match=r"built with PlantConfig\(visual_shapes=False\)"):
            plant.render()


def test_the_feedback_block_steps_exactly_as_step_does_saturation_included(scenario, model, rng):
    """``step_feedback`` (the env's 25-step block, on Python floats) moves the arm, the cups and
    the clock bit-identically to ``step`` called with the same law, and saturates where it does."""
    q0 = default_start(scenario)
    k_q, k_qd = 4000.0 * np.ones(6), 40.0 * np.ones(6)
    g = model.gravity_torque(q0)
    offset = g + k_q * q0 + 900.0 * rng.standard_normal((400, 6))  # stiff and loud: many steps saturate
    with Plant(scenario) as plant, Plant(scenario) as loop:
        q, qd, tau, cut_steps = plant.step_feedback(offset, k_q, k_qd)
        rows, saturated = [], 0
        for row in offset:
            loop.step(row - k_q * loop._q - k_qd * loop._qd)
            rows.append((loop._q, loop._qd, loop.tau_applied_nm))
            saturated += bool(loop.saturated.any())
        assert np.array_equal(q, np.array([r[0] for r in rows])) and np.array_equal(qd, np.array([r[1] for r in rows]))
        assert np.array_equal(tau, np.array([r[2] for r in rows]))
        assert np.array_equal(plant.cup_positions_E(), loop.cup_positions_E())
        assert (plant.t_s, plant.steps) == (loop.t_s, loop.steps) and np.array_equal(plant.q, loop.q)
        assert 0 < cut_steps == saturated < len(tau)
        assert np.abs(q[-1] - q0).max() > 1e-3


def test_the_held_torque_block_steps_exactly_as_step_does(scenario, model, rng):
    """The torque mode's block (``SimBackend.apply_torque``: the feedback block with zero gains)
    moves the arm, the cups and the clock bit-identically to ``Plant.step`` holding each torque,
    and saturates where it does."""
    g = model.gravity_torque(default_start(scenario))
    torques = loud_torques(g, rng, 16, amp_nm=900.0)  # loud: some joints saturate
    with SimBackend(scenario) as backend, Plant(scenario) as loop:
        saturated = 0
        for tau in torques:
            block = backend.apply_torque(tau, 25)
            rows = []
            for _ in range(25):
                loop.step(tau)
                rows.append((loop._q, loop._qd, loop.tau_applied_nm))
                saturated += bool(loop.saturated.any())
            for i, got in enumerate((block.q, block.qd, block.tau_nm)):
                assert np.array_equal(got, np.array([r[i] for r in rows]))
        plant = backend.plant
        assert np.array_equal(plant.cup_positions_E(), loop.cup_positions_E())
        assert (plant.t_s, plant.steps) == (loop.t_s, loop.steps)
        assert 0 < backend.saturated_steps == saturated < 16 * 25
        assert np.abs(plant.q - default_start(scenario)).max() > 1e-3


def test_torques_saturate_at_table_3(scenario):
    with Plant(scenario, PlantConfig(with_cups=False)) as plant:
        plant.step(np.full(6, 1e5))
        assert np.array_equal(plant.tau_applied_nm, scenario.limits.tau_max_nm)
        assert plant.saturated.all()


def test_coulomb_friction_holds_and_then_yields(scenario, model):
    """Joint 6 at rest stays below its Coulomb torque and accelerates at (tau - tau_c)/J above it."""
    fc = scenario.friction.coulomb_nm[5]
    q0 = default_start(scenario)
    results = []
    for extra in (0.5 * fc, 1.5 * fc):
        with Plant(scenario, PlantConfig(with_cups=False), q0=q0) as plant:
            for _ in range(250):
                tau = model.gravity_torque(plant.q) + 5000.0 * (q0 - plant.q) - 300.0 * plant.qd
                tau[5] = model.gravity_torque(plant.q)[5] + extra
                plant.step(tau)
            results.append(plant.qd[5])
    assert abs(results[0]) < 2e-3
    assert results[1] > 0.5
