"""The WaiterEnv backend "hil": same protocol as "sim", the robot driven through the CAN stack."""
import numpy as np
import pytest

from support import gentle_plan
from waiter_env.env.protocols import Backend, make_backend


def track_plan(backend, plan, block=25):
    qs = []
    for i in range(0, len(plan.t) - 1, block):
        qs.append(backend.track(plan.q[i:i + block], plan.qd[i:i + block], plan.tau_ff[i:i + block]).q)
    return np.concatenate(qs)


@pytest.fixture(scope="module")
def plan(scenario, model):
    return gentle_plan(scenario, model, t_e=0.3, ds=0.008, n=8)


def test_hil_backend_tracks_like_sim_and_reports_bus_and_drives(scenario, plan):
    errors = {}
    for name in ("sim", "hil"):
        with make_backend(name, scenario, q0=plan.q[0], with_cups=False) as backend:
            assert isinstance(backend, Backend)
            q = track_plan(backend, plan)
            errors[name] = np.abs(plan.q[1:len(q) + 1] - q).max(axis=0)
            info = backend.info()
    # within twice the direct errors (a floor of 10 urad: both are micro-radians on this gentle plan)
    assert np.all(errors["hil"] <= 2.0 * errors["sim"] + 1e-5), errors
    assert info["backend"] == "hil" and info["bus"]["load_worst"] == pytest.approx(1950e-6 / 4e-3)
    assert all(d["state"] == "OPERATION ENABLED" for d in info["drives"])
    assert info["syncs"] == int(np.ceil((len(plan.t) - 1) / 10)) and info["drive_faults"] == []


def test_hil_backend_torque_mode_and_bit_exact_reset(scenario, model, plan):
    with make_backend("hil", scenario, q0=plan.q[0], with_cups=False) as backend:
        hold = model.gravity_torque(plan.q[0])
        first = backend.apply_torque(hold, 50)
        assert all(d["statusword"] == "0x1237" for d in backend.info()["drives"])  # bit 12: follows (cst)
        assert np.abs(first.q[-1] - plan.q[0]).max() < 1e-3  # gravity held through CST
        assert np.allclose(first.tau_nm[-1], hold, atol=0.3)  # per-mille quantisation of rated torque
        backend.reset(seed=3)
        again = backend.apply_torque(hold, 50)
        assert np.array_equal(first.q, again.q)


def test_hil_backend_refuses_a_setpoint_beyond_the_limits(scenario, plan):
    from hil.safety import SafetyError
    with make_backend("hil", scenario, q0=plan.q[0], with_cups=False) as backend:
        qd = plan.qd[:5].copy()
        qd[3, 1] = 5.0  # joint 2: Table 3 allows 4.3 rad/s
        with pytest.raises(SafetyError, match=r"sample 3 .* joint 2: velocity 5 outside \+-4.3 rad/s"):
            backend.track(plan.q[:5], qd, plan.tau_ff[:5])
        assert backend.state().t_s == 0.0  # nothing was sent, nothing moved
