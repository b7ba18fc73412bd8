"""Control: eq. (11) feed-forward, the cup payload, and the cascaded PD's gains and loop."""
import numpy as np
import pinocchio as pin
import pytest

from waiter_env.control import (DEFAULT_BANDWIDTH_RAD_S, CascadedPD, CascadedPDGains, ControlError, FeedForward,
                                default_gains, feedforward_model, with_cup_payload)
from waiter_env.plant.simulation import default_start
from waiter_env.robot.batch import _openmp_settings


def test_feedforward_is_the_regressor_times_the_parameters(model, rng):
    """Eq. (11): FF = Theta(q, qd, qdd) pi, also for a parameter vector that is not the URDF's."""
    pi = model.standard_parameters() * (1.0 + 0.2 * rng.standard_normal(72))
    ff = FeedForward(model.with_parameters(pi))
    q, qd, qdd = rng.normal(size=(3, 5, 6))
    expected = np.array([model.regressor(*k) @ pi for k in zip(q, qd, qdd)])
    assert np.allclose(ff.torque(q, qd, qdd), expected, atol=1e-9)
    assert np.array_equal(FeedForward(None).torque(q, qd, qdd), np.zeros((5, 6)))


def test_the_batched_feedforward_is_the_per_sample_rnea_bit_for_bit(model, rng):
    """FeedForward's one-call batch (rneaInParallel) gives the loop's torques exactly, for blocks
    of the env's size and others, and leaves the thread's OpenMP settings, which torch shares, as
    they were: pinocchio sets them to one thread and no dynamic adjustment."""
    torch = pytest.importorskip("torch")
    ff = FeedForward(model)
    assert ff._batch.available
    *_, get_dynamic, set_dynamic = _openmp_settings()
    threads, dynamic = torch.get_num_threads(), get_dynamic()
    torch.set_num_threads(2)
    set_dynamic(1)
    try:
        for k in (1, 2, 25, 101):
            q, qd, qdd = rng.normal(0.0, 2.0, (3, k, 6))
            assert np.array_equal(ff.torque(q, qd, qdd), model.inverse_dynamics(q, qd, qdd))
            assert torch.get_num_threads() == 2 and get_dynamic() == 1
    finally:
        torch.set_num_threads(threads)
        set_dynamic(dynamic)


def test_cup_payload_adds_the_cups_weight_through_their_jacobians(scenario, model):
    """Static torque difference = sum over cups of J_cup^T (m_cup g), the cups held as point masses
    (their own rotational inertia does not act at rest)."""
    q = default_start(scenario)
    loaded = with_cup_payload(model, scenario.cups)
    diff = loaded.gravity_torque(q) - model.gravity_torque(q)
    model.forward(q)
    pin.computeJointJacobians(model.model, model.data, q)
    expected = np.zeros(6)
    for f in model.cup_frames:
        J = pin.getFrameJacobian(model.model, model.data, f, pin.LOCAL_WORLD_ALIGNED)[:3]
        expected += J.T @ (scenario.cups.mass_kg * np.array([0.0, 0.0, scenario.plant.gravity_m_s2]))
    assert np.allclose(diff, expected, atol=1e-9)
    assert abs(diff[4]) > 0.5  # 0.6 kg about 0.2 m from joint 5: a real load


def test_feedforward_kinds(model, tmp_path):
    assert feedforward_model(model, "none") is None
    assert feedforward_model(model, "nominal") is model
    with pytest.raises(ControlError, match="needs an identified model file"):
        feedforward_model(model, "identified")
    with pytest.raises(ControlError, match="unknown feed-forward 'exact'"):
        feedforward_model(model, "exact")


def test_gains_scale_with_inertia_and_refuse_an_unstable_loop(scenario, model):
    q0 = default_start(scenario)
    gains = default_gains(model, q0, scenario.plant.dt_s)
    m_ii = np.diag(pin.crba(model.model, model.data, q0))
    w = DEFAULT_BANDWIDTH_RAD_S
    assert np.allclose(gains.stiffness_nm_rad, m_ii * w**2)  # critically damped: k = M w^2
    assert np.allclose(gains.kv_nm_s_rad, 2 * m_ii * w)  # d = 2 M w
    too_fast = CascadedPDGains.from_inertia(m_ii, bandwidth_rad_s=3000.0)
    with pytest.raises(ControlError, match=r"joint 1: kv dt / M_ii = 2\.40 >= 2"):
        too_fast.check_stable(scenario.plant.dt_s)


def simulate_inertia(gains, m_ii, dt, steps, q_ref, disturbance=0.0):
    """A joint of inertia m_ii under the cascaded PD (explicit, one sample late), semi-implicit Euler."""
    pd = CascadedPD(gains, dt)
    q, qd, trace = np.zeros_like(m_ii), np.zeros_like(m_ii), []
    for _ in range(steps):
        tau = pd.torque(q_ref, np.zeros_like(q), q, qd) + disturbance
        qd = qd + dt * tau / m_ii
        q = q + dt * qd
        trace.append(q.copy())
    return np.array(trace)


def test_cascaded_pd_step_response_is_well_damped_at_every_inertia():
    """From wrist (1e-2 kg m^2) to base (45 kg m^2): same settling, overshoot under 5 %."""
    m_ii = np.array([45.0, 9.6, 0.15, 0.0102])
    gains = CascadedPDGains.from_inertia(m_ii, bandwidth_rad_s=150.0)
    trace = simulate_inertia(gains, m_ii, 4e-4, 500, np.full(4, 1e-3))
    assert np.all(trace.max(axis=0) < 1.05e-3)
    assert np.allclose(trace[-1], 1e-3, rtol=1e-3)  # settled within 0.2 s
    t_90 = np.argmax(trace > 0.9e-3, axis=0)
    assert np.ptp(t_90) <= 1  # the same rise time for all inertias


def test_velocity_integral_removes_the_offset_of_a_constant_load():
    m_ii = np.array([0.15])
    pd_only = CascadedPDGains.from_inertia(m_ii)
    with_i = CascadedPDGains.from_inertia(m_ii, integral_ratio=0.2)
    load = -2.0  # N m, e.g. an unmodelled payload
    offset_pd = simulate_inertia(pd_only, m_ii, 4e-4, 5000, np.zeros(1), load)[-1]
    offset_pi = simulate_inertia(with_i, m_ii, 4e-4, 5000, np.zeros(1), load)[-1]
    assert abs(offset_pd[0] - load / pd_only.stiffness_nm_rad[0]) < 1e-6
    assert abs(offset_pi[0]) < 1e-3 * abs(offset_pd[0])


def test_one_axis_gains_give_the_same_law(scenario, model, rng):
    gains = CascadedPDGains.for_model(model, default_start(scenario), integral_ratio=0.1)
    full = CascadedPD(gains, 4e-4)
    axes = [CascadedPD(gains.axis(j), 4e-4) for j in range(6)]
    for _ in range(5):
        q_ref, qd_ref, q, qd = rng.normal(size=(4, 6))
        tau = full.torque(q_ref, qd_ref, q, qd)
        per_axis = [axes[j].torque(q_ref[j:j + 1], qd_ref[j:j + 1], q[j:j + 1], qd[j:j + 1])[0] for j in range(6)]
        assert np.allclose(tau, per_axis, rtol=1e-14)


def test_negative_gain_is_refused():
    with pytest.raises(ControlError, match="kv_nm_s_rad must be finite and >= 0"):
        CascadedPDGains(kp_pos_1_s=np.ones(6), kv_nm_s_rad=-np.ones(6))
