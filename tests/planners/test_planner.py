"""The time-optimal waiter plan for the paper's scenario, its TOPP-RA baseline and bad input."""
import numpy as np
import pytest

import waiter_cli
from planners.ocp import OcpOptions, PlanningError, WaiterOcp, plan, solve_with_refinement
from planners.toppra_baseline import plan_level_tray
from waiter_env.control import with_cup_payload
from waiter_env.trajectory import Trajectory

FAMILIES = ("joint_velocity", "torque", "non_slip", "acceleration", "jerk")


def test_paper_scenario_solves_within_limits(paper_plan):
    meta = paper_plan.meta
    assert meta["solver"]["status"] == "Solve_Succeeded" and meta["solver"]["success"]
    assert 0.5 < meta["t_e"] < 3.0
    for family in FAMILIES:
        assert meta["constraint_ratio"][family] <= 1.0 + 1e-3, family
    assert len(meta["constraint_ratio"]["non_slip_per_cup"]) == 4


def test_plan_is_near_time_optimal_and_tilts(paper_plan):
    meta = paper_plan.meta
    assert meta["active_fraction"] >= 0.75
    # the time-optimal motion rides on some limit: velocity or friction cone within 1 %
    assert max(meta["constraint_ratio"]["joint_velocity"], meta["constraint_ratio"]["non_slip"]) > 0.99
    assert meta["tilt_max_deg"] > 30.0  # centrifugal accelerations are met by tilting (paper: 75 deg)
    assert meta["tilt_end_deg"][0] < 1e-3 and meta["tilt_end_deg"][1] < 1e-3  # level at both ends
    assert meta["cup_v_max_m_s"] > 2.0 and meta["cup_a_max_m_s2"] > 9.81


def test_tilting_beats_level_tray_and_level_ocp_matches_toppra(paper_plan):
    lv = paper_plan.meta["level_tray"]
    assert paper_plan.meta["t_e"] < lv["toppra_t_e"]
    assert lv["ocp_status"] == "Solve_Succeeded"
    assert abs(lv["ocp_t_e"] / lv["toppra_t_e"] - 1.0) < 0.10
    assert lv["time_gained_by_tilting_s"] == pytest.approx(lv["toppra_t_e"] - paper_plan.meta["t_e"])


def test_trajectory_rest_to_rest_and_consistent(paper_plan, model, scenario, tmp_path):
    traj = paper_plan
    x = traj.x_nodes
    assert x[0, 0] == pytest.approx(0.0, abs=1e-9) and x[-1, 0] == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(x[[0, -1], 4:], 0.0, atol=1e-8)  # rest: p_dot = p_ddot = 0
    assert np.all(np.diff(traj.t) > 0) and np.diff(traj.t).max() == pytest.approx(scenario.plant.dt_s, rel=1e-6)
    # the nodes are one exact jerk-chain rollout (eq. 22)
    from waiter_env.trajectory import rollout
    np.testing.assert_allclose(rollout(x[0], traj.u, np.diff(traj.t_nodes)), x, atol=1e-6)
    k = len(traj.t) // 3
    loaded = with_cup_payload(model, scenario.cups)  # the plan's torques carry the cups (eq. 29)
    np.testing.assert_allclose(traj.tau_ff[k], loaded.inverse_dynamics(traj.q[k], traj.qd[k], traj.qdd[k]))
    assert traj.meta["cup_payload"] is True
    assert np.abs(traj.tau_ff[k] - model.inverse_dynamics(traj.q[k], traj.qd[k], traj.qdd[k])).max() > 1.0
    traj.save(tmp_path / "plan.npz")
    back = Trajectory.load(tmp_path / "plan.npz")
    assert back.meta["t_e"] == pytest.approx(traj.t_e)
    np.testing.assert_allclose(back.q, traj.q)


def test_dense_refinement_and_warm_resolve(scenario, model):
    """With zero tolerance the overshoot between nodes is tightened away; then mu +5 % warm."""
    baseline = plan_level_tray(scenario, model)
    ocp = WaiterOcp(scenario, model, OcpOptions(progress=False, dense_tolerance=0.0, refinements=3))
    reports, check = solve_with_refinement(ocp, ocp.initial_guess(baseline))
    assert len(reports) >= 2 and all(r.success for r in reports)
    tightened = np.concatenate([v for v in ocp.tighten.values()])
    assert tightened.min() < 1.0 and tightened.min() > 0.99
    assert check["max_ratio"] <= 1.0 + 5e-5
    assert reports[-1].t_e >= reports[0].t_e - 1e-6  # tighter limits cannot be faster
    warm = ocp.resolve(scenario.cups.mu * 1.05)
    assert warm.success
    assert warm.t_e < reports[-1].t_e  # more friction, shorter motion
    assert warm.iterations < reports[0].iterations


def test_toppra_baseline_respects_its_limits(scenario, model):
    base = plan_level_tray(scenario, model)
    t = np.linspace(0, base.t_e, 400)
    q, qd, qdd = base.joint_trajectory(t)
    assert np.abs(qd / (0.9 * scenario.limits.qd_max_rad_s)).max() <= 1.0 + 1e-6
    forces = np.array([model.cup_specific_forces(*k) for k in zip(q, qd, qdd)])
    ratio = np.hypot(forces[..., 0], forces[..., 1]) / (0.9 * scenario.cups.mu * forces[..., 2])
    assert ratio.max() < 1.01  # polyhedral cone, collocated on 800 grid points
    assert ratio.max() > 0.95  # and the level tray is limited by friction
    # the tray stays level all along
    tilt = [np.degrees(np.arccos(model.tray_pose(qi)[0][2, 2])) for qi in q[::40]]
    assert max(tilt) < 1e-4  # degrees; arccos near 1 amplifies round-off


def test_infeasible_limits_fail_at_once_with_one_line(scenario):
    weak = scenario.replace(limits__tau_max_nm=[1126.0, 100.0, 849.0, 264.0, 615.0, 189.0])
    with pytest.raises(PlanningError, match="infeasible limits.*torque of joint 2") as err:
        plan(weak, options=OcpOptions(progress=False, compile=False))
    assert "\n" not in str(err.value)


def test_ipopt_failure_names_status(scenario):
    with pytest.raises(PlanningError, match="status Maximum_Iterations_Exceeded"):
        plan(scenario, options=OcpOptions(progress=False, max_iter=3, level_check=False, n_intervals=40,
                                          compile=False))


def test_cli_bad_input_leaves_no_plan(tmp_path, capsys, scenario):
    text = (scenario.urdf.parent.parent / "scenarios" / "paper.toml").read_text()
    bad = tmp_path / "weak.toml"
    bad.write_text(text.replace("tau_max_nm = [1126.0, 1126.0,", "tau_max_nm = [1126.0, 100.0,"))
    out = tmp_path / "plan"
    assert waiter_cli.main(["plan", "--scenario", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "infeasible limits" in err[0]
    assert not (out / "plan.npz").exists() and not (out / "plan.json").exists()
    assert waiter_cli.main(["plan", "--mu", "-0.3", "--out", str(out)]) == 2
    assert "--mu must be > 0" in capsys.readouterr().err


def test_cli_writes_plan_and_figures(tmp_path, capsys):
    out = tmp_path / "plan"
    assert waiter_cli.main(["plan", "--out", str(out), "--intervals", "80", "--no-level-check"]) == 0
    traj = Trajectory.load(out / "plan.npz")
    assert traj.meta["solver"]["success"] and traj.meta["ocp"]["n_intervals"] == 80
    assert traj.meta["model"] == "nominal" and traj.meta["level_tray"]["ocp_t_e"] is None
    assert traj.t_e < traj.meta["level_tray"]["toppra_t_e"]
    for name in ("velocities", "torques", "cups", "path_wrist", "tilt"):
        assert (out / f"plan_{name}.png").stat().st_size > 10_000
    assert "t_e =" in capsys.readouterr().out
