"""Pinocchio and PyBullet are one model; the regressor, friction and cup forces are consistent."""
import numpy as np
import pytest

from waiter_env.plant.simulation import Plant, PlantConfig
from waiter_env.robot.truth import true_robot_model


@pytest.fixture(scope="module")
def bare_plant(scenario):
    plant = Plant(scenario, PlantConfig(with_cups=False))
    yield plant
    plant.close()


def random_states(model, rng, n):
    lo, hi = model.q_min_rad, model.q_max_rad
    for _ in range(n):
        yield (rng.uniform(lo, hi), rng.uniform(-1, 1, 6) * model.qd_max_rad_s, rng.uniform(-20, 20, 6))


def test_pybullet_inverse_dynamics_equals_pinocchio_rnea(bare_plant, scenario, model, rng):
    """The plant is the true robot: Pinocchio on plant.urdf (truth applied) is the plant's
    dynamics, and the nominal model is measurably not."""
    true_model = true_robot_model(scenario)
    worst_nominal = 0.0
    for q, qd, qdd in random_states(model, rng, 50):
        tau_pb = np.array(bare_plant.client.calculateInverseDynamics(
            bare_plant.robot_id, q.tolist(), qd.tolist(), qdd.tolist()))
        tau_pin = true_model.rigid_body_torque(q, qd, qdd)
        assert np.allclose(tau_pb, tau_pin, rtol=1e-6, atol=1e-6 * np.abs(tau_pin).max())
        worst_nominal = max(worst_nominal, np.abs(model.rigid_body_torque(q, qd, qdd) - tau_pb).max())
    assert worst_nominal > 10.0  # N m: the truth's masses are 5-20 % off


# PyBullet 3.2.7's pip wheel hands link states out in single precision (getLinkState returns
# float32-rounded values: 7e-8 m at 2 m), so the tray pose from PyBullet can match Pinocchio only
# to a few float32 ulps. Double-precision paths are held to 1e-9 m in the next test.
PYBULLET_LINK_STATE_TOL_M = 3e-7


def test_tray_forward_kinematics_agree_with_pybullet(bare_plant, model, rng):
    worst = 0.0
    for q, _, _ in random_states(model, rng, 50):
        for j in range(6):
            bare_plant.client.resetJointState(bare_plant.robot_id, j, q[j], 0.0)
        R_pb, p_pb = bare_plant.tray_pose()
        R_pin, p_pin = model.tray_pose(q)
        worst = max(worst, np.abs(p_pb - p_pin).max())
        assert np.abs(R_pb - R_pin).max() < PYBULLET_LINK_STATE_TOL_M
    assert worst < PYBULLET_LINK_STATE_TOL_M


def test_tray_forward_kinematics_to_1e_9(model, rng):
    """Pinocchio's tray frame equals the chain built from the URDF's own numbers, to 1e-9 m."""
    from scipy.spatial.transform import Rotation
    import xml.etree.ElementTree as ET
    joints = {j.get("name"): j for j in ET.parse(model.urdf).getroot().findall("joint")}

    def placement(name, angle):
        j = joints[name]
        o = j.find("origin")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in o.get("rpy", "0 0 0").split()]).as_matrix()
        T[:3, 3] = [float(v) for v in o.get("xyz").split()]
        if j.get("type") == "revolute":
            axis = np.array([float(v) for v in j.find("axis").get("xyz").split()])
            M = np.eye(4)
            M[:3, :3] = Rotation.from_rotvec(axis * angle).as_matrix()
            T = T @ M
        return T

    for q, _, _ in random_states(model, rng, 50):
        T = np.eye(4)
        for i in range(6):
            T = T @ placement(f"joint_{i + 1}", q[i])
        T = T @ placement("tray_joint", 0.0)
        R_pin, p_pin = model.tray_pose(q)
        assert np.abs(T[:3, 3] - p_pin).max() < 1e-9
        assert np.abs(T[:3, :3] - R_pin).max() < 1e-9


def test_urdf_limits_are_table_3(scenario, model):
    assert np.array_equal(model.tau_max_nm, scenario.limits.tau_max_nm)
    assert np.array_equal(model.qd_max_rad_s, scenario.limits.qd_max_rad_s)
    assert model.tau_max_nm[0] == 1126.0 and model.qd_max_rad_s[5] == 17.6


def test_regressor_reproduces_inverse_dynamics_with_friction(model, rng):
    pi = model.standard_parameters()
    assert pi.shape == (72,)
    for q, qd, qdd in random_states(model, rng, 20):
        Y = model.regressor(q, qd, qdd)
        assert Y.shape == (6, 72)
        assert np.allclose(Y @ pi, model.inverse_dynamics(q, qd, qdd), atol=1e-9)
        friction = model.inverse_dynamics(q, qd, qdd) - model.rigid_body_torque(q, qd, qdd)
        assert np.allclose(friction, model.friction.torque(qd))
        assert np.all(np.sign(friction) == np.sign(qd))


def test_level_tray_at_rest_feels_only_gravity(scenario, model):
    q123 = model.ik_wrist(scenario.wrist_path().position(0.3))
    q = np.concatenate([q123, model.level_tray_wrist(q123)])
    f = model.cup_specific_forces(q, np.zeros(6), np.zeros(6))
    assert f.shape == (4, 3)
    assert np.allclose(f, [0.0, 0.0, scenario.plant.gravity_m_s2], atol=1e-9)


def test_cup_specific_force_matches_finite_differences(model, rng):
    """eq. (19) from pinocchio's classical acceleration equals d^2/dt^2 of the cup positions."""
    q0, qd, qdd = next(random_states(model, rng, 1))
    h = 1e-4
    pos = [model.cup_positions(q0 + qd * t + 0.5 * qdd * t**2) for t in (-h, 0.0, h)]
    acc_I = (pos[0] - 2 * pos[1] + pos[2]) / h**2
    R, _ = model.tray_pose(q0)
    expected = (acc_I - model.model.gravity.linear) @ R
    assert np.allclose(model.cup_specific_forces(q0, qd, qdd), expected, atol=1e-4)


def test_with_parameters_reproduces_the_regressor(model, rng):
    pi = model.standard_parameters() * rng.uniform(0.5, 1.5, 72)
    other = model.with_parameters(pi)
    for q, qd, qdd in random_states(model, rng, 10):
        assert np.allclose(other.inverse_dynamics(q, qd, qdd), model.regressor(q, qd, qdd) @ pi, atol=1e-9)
    assert np.allclose(model.with_parameters(model.standard_parameters()).model.inertias[3].mass,
                       model.model.inertias[3].mass)
