"""Wrist-centre IK (eq. 13) round trip, its derivatives, the wrist angles and the path (eqs. 14-16)."""
import numpy as np
import pytest

from waiter_env.errors import UnreachableError
from waiter_env.robot.path import WristPath
from waiter_env.robot.wrist_ik import IKConfig


def random_reachable_points(model, rng, n):
    """Wrist centres of random configurations on the model's branch, away from singularities."""
    pts = []
    while len(pts) < n:
        q1 = rng.uniform(-2.5, 2.5)
        q2 = rng.uniform(-0.6, 2.2)
        q3 = rng.uniform(0.1, 2.2) * (1 if model.ik_config.elbow == "up" else -1)
        g = model.geometry
        rho = g.a2_m * np.sin(q2) + g.d4_m * np.sin(q2 + q3)  # > 0: in front of joint 1's axis
        if rho > 0.1:
            pts.append(np.array(model.wrist_position(np.array([q1, q2, q3, 0, 0, 0]))))
    return pts


def test_ik_round_trip_1000_points(model, rng):
    worst = 0.0
    for r in random_reachable_points(model, rng, 1000):
        q123 = model.ik_wrist(r)
        r_back = model.wrist_position(np.concatenate([q123, np.zeros(3)]))
        worst = max(worst, np.abs(r_back - r).max())
    assert worst < 1e-9


def test_unreachable_point_gets_a_clear_error(model):
    with pytest.raises(UnreachableError, match=r"out of reach: 2\.\d+ m from the shoulder"):
        model.ik_wrist([2.5, 0.0, 0.55])


def test_ik_velocity_and_acceleration_match_finite_differences(scenario, model):
    path = scenario.wrist_path()
    s0, sd, sdd, h = 0.37, 0.8, 1.3, 1e-5

    def q_at(t):
        s = s0 + sd * t + 0.5 * sdd * t**2
        return model.ik_wrist(path.position(s))

    r, rd, rdd = path.kinematics(s0, sd, sdd)
    q, qd, qdd = model.ik_wrist(r, rd, rdd)
    qd_fd = (q_at(h) - q_at(-h)) / (2 * h)
    qdd_fd = (q_at(h) - 2 * q_at(0.0) + q_at(-h)) / h**2
    assert np.allclose(qd, qd_fd, atol=1e-7)
    assert np.allclose(qdd, qdd_fd, atol=1e-4)


def test_ik_velocity_matches_pinocchio_jacobian(model, rng):
    import pinocchio as pin
    for r in random_reachable_points(model, rng, 20):
        q123 = model.ik_wrist(r)
        q = np.concatenate([q123, np.zeros(3)])
        J = pin.computeFrameJacobian(model.model, model.data, q, model.wrist_frame,
                                     pin.LOCAL_WORLD_ALIGNED)[:3, :3]
        rd = rng.normal(size=3)
        _, qd = model.ik_wrist(r, rd)
        assert np.allclose(J @ qd, rd, atol=1e-9)


@pytest.mark.parametrize("elbow", ["up", "down"])
@pytest.mark.parametrize("shoulder", ["front", "back"])
def test_every_ik_branch_round_trips(scenario, shoulder, elbow):
    from waiter_env.robot.model import RobotModel
    model = RobotModel(scenario.urdf, ik_config=IKConfig(shoulder, elbow))
    r = np.array([0.9, 0.4, 0.8])
    q = model.ik_wrist(r)
    assert (q[2] > 0) == (elbow == "up")
    assert np.allclose(model.wrist_position(np.concatenate([q, np.zeros(3)])), r, atol=1e-12)


def test_wrist_angles_reproduce_the_tray_orientation(model, rng):
    from scipy.spatial.transform import Rotation
    for _ in range(50):
        q123 = model.ik_wrist(random_reachable_points(model, rng, 1)[0])
        R_IE = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        q456 = model.wrist_angles(q123, R_IE)
        R, _ = model.tray_pose(np.concatenate([q123, q456]))
        assert np.allclose(R, R_IE, atol=1e-9)
        assert q456[1] > 0  # the default "flip" branch


def test_level_tray_is_level(scenario, model):
    for s in np.linspace(0, 1, 11):
        q123 = model.ik_wrist(scenario.wrist_path().position(s))
        R, _ = model.tray_pose(np.concatenate([q123, model.level_tray_wrist(q123)]))
        assert np.allclose(R[:, 2], [0, 0, 1], atol=1e-12)


def test_path_ends_at_the_first_and_last_control_points(scenario):
    path = scenario.wrist_path()
    cp = scenario.path.control_points_m
    assert np.allclose(path.position(0.0), cp[0], atol=1e-15)
    assert np.allclose(path.position(1.0), cp[-1], atol=1e-15)
    assert path.spline.k == 4 and len(cp) == 5


def test_path_derivatives_match_finite_differences(scenario):
    path = scenario.wrist_path()
    h = 1e-4
    for s in np.linspace(0.01, 0.99, 25):
        d1 = (path.position(s + h) - path.position(s - h)) / (2 * h)
        d2 = (path.position(s + h) - 2 * path.position(s) + path.position(s - h)) / h**2
        assert np.allclose(path.tangent(s), d1, atol=1e-6)
        assert np.allclose(path.curvature_vector(s), d2, atol=1e-5)


def test_path_kinematics_are_eqs_15_and_16():
    path = WristPath(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [2, 1, 1], [2, 2, 2.0]]))
    r, rd, rdd = path.kinematics(0.4, 2.0, -3.0)
    assert np.allclose(rd, path.tangent(0.4) * 2.0)
    assert np.allclose(rdd, path.curvature_vector(0.4) * 4.0 + path.tangent(0.4) * -3.0)
