"""The shared trajectory file: exact chain integration, IK-derived joints, atomic, validated I/O."""
import numpy as np
import pytest

from waiter_env.errors import PlanFileError
from waiter_env.trajectory import Trajectory, propagate, sample_chain
from support import small_plan


def test_propagate_is_the_exact_integrator_chain():
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=12), rng.normal(size=4)
    halves = propagate(propagate(x, u, 0.05), u, 0.05)
    assert np.allclose(halves, propagate(x, u, 0.1), atol=1e-14)
    assert np.allclose(propagate(x, u, 0.1)[8:], x[8:] + 0.1 * u)


def test_dense_samples_hit_the_nodes(scenario, model):
    plan = small_plan(scenario, model)
    at_nodes = sample_chain(plan.t_nodes, plan.x_nodes, plan.u, plan.t_nodes)
    assert np.allclose(at_nodes, plan.x_nodes, atol=1e-12)
    assert plan.t[0] == 0.0 and abs(plan.t[-1] - plan.t_e) < 1e-12
    assert np.allclose(np.diff(plan.t)[:-1], scenario.plant.dt_s)


def test_joint_rates_are_derivatives_of_joint_positions(scenario, model):
    plan = small_plan(scenario, model)
    dt = scenario.plant.dt_s
    qd_fd = np.gradient(plan.q, dt, axis=0)
    assert np.abs(qd_fd - plan.qd)[2:-2].max() < 1e-5
    assert np.allclose(model.wrist_position(plan.q[0]), scenario.wrist_path().position(0.0))


def test_save_load_round_trip_and_non_finite_rejected(tmp_path, scenario, model):
    plan = small_plan(scenario, model)
    plan.save(tmp_path / "plan.npz")
    back = Trajectory.load(tmp_path / "plan.npz")
    assert np.array_equal(back.q, plan.q) and back.meta["t_e"] == 3.0
    assert not list(tmp_path.glob(".*part*"))
    plan.q[5, 2] = np.nan
    with pytest.raises(PlanFileError, match=r"q holds a non-finite value nan at index \(5, 2\)"):
        plan.save(tmp_path / "bad.npz")
    assert not (tmp_path / "bad.npz").exists()


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(PlanFileError, match="trajectory file not found"):
        Trajectory.load(tmp_path / "nope.npz")
