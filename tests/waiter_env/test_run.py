"""Executing plans in the plant: the paper's plan with FF + PD, nominal and identified FF, PD alone."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from waiter_env.plant.backend import SimBackend
from waiter_env.control import FeedForward, feedforward_model
from waiter_env.run.execute import execute_plan
from waiter_env.scenario import load_scenario
from waiter_env.trajectory import Trajectory
from support import small_plan



@pytest.fixture(scope="module")
def identified(tmp_path_factory) -> Path:
    """An identified.json made here by `waiter identify` on the true plant (the stored excitation,
    one measured period)."""
    from waiter_cli import main

    out = tmp_path_factory.mktemp("identified")
    assert main(["identify", "--out", str(out), "--periods", "1", "--quiet"]) == 0
    return out / "identified.json"


@pytest.fixture(scope="module")
def identified_plan(identified) -> Trajectory:
    """The paper's time-optimal plan made on the identified model, the cups as payload (~10 s)."""
    ocp = pytest.importorskip("planners.ocp")
    from waiter_env.robot.identified import identified_model

    scenario = load_scenario()
    return ocp.plan(scenario, identified_model(scenario.robot_model(), identified), ocp.OcpOptions(progress=False))


@pytest.fixture(scope="module")
def runs(identified_plan, identified):
    """The plan executed in the true plant with each feed-forward: {kind: (trace, summary)}."""
    return {kind: paper_run(identified_plan, kind, identified) for kind in ("identified", "nominal", "none")}


def paper_run(plan: Trajectory, kind: str, identified_path: Path | None = None, plant_mu: float | None = None):
    """``plan`` executed in the plant with feed-forward ``kind``, the cups as payload: (trace,
    summary). ``plant_mu``: the cups' friction in the plant, if not the scenario's."""
    scenario = load_scenario()
    model = feedforward_model(scenario.robot_model(), kind, identified_path, cups=scenario.cups)
    plant_scenario = scenario if plant_mu is None else scenario.replace(cups__mu=plant_mu, uncertainty={})
    with SimBackend(plant_scenario, q0=plan.q[0]) as backend:
        trace = execute_plan(plan, backend, FeedForward(model), settle_s=0.1, progress=False)
    return trace, trace.summary(scenario.limits.tau_max_nm)


def test_fig13_identified_feedforward_tracks_within_1e4_rad_and_beats_nominal_and_pd(runs):
    """Fig. 13 on the true robot: identified FF + PD <= 1e-4 rad, the nominal model's FF at least
    3x worse, PD alone at least 10x worse; the cups stick in the identified run."""
    worst = {kind: max(summary["max_tracking_error_rad"]) for kind, (_, summary) in runs.items()}
    assert worst["identified"] <= 1e-4, worst
    assert worst["nominal"] >= 3 * worst["identified"], worst
    assert worst["none"] >= 10 * worst["identified"], worst
    assert max(runs["identified"][1]["max_cup_slip_m"]) < 1e-3


def test_plan_on_the_identified_model_holds_on_the_true_robot(identified_plan, runs):
    """The torques the true robot (plant.urdf + cups) needs for the plan stay within Table 3, and
    no run saturates a step."""
    from waiter_env.run.cli import torques_on_true_robot

    true = torques_on_true_robot(identified_plan, load_scenario())
    assert true["within_limits"] and max(true["max_torque_ratio"]) > 0.4, true
    for kind, (_, summary) in runs.items():
        assert summary["saturated_steps"] == 0 and summary["torque_within_limit"], kind


def test_slip_is_in_the_tray_plane_and_sink_is_separate(runs):
    """The contact settles some micrometres along -z of E; that is not slip."""
    trace, summary = runs["identified"]
    sink = np.array(summary["max_cup_sink_m"])
    assert np.all(sink > 1e-7) and np.all(sink < 1e-4)
    in_plane = np.linalg.norm(trace.cups_E[:, :, :2] - trace.cups_E[:1, :, :2], axis=2)
    np.testing.assert_allclose(trace.cup_slip_m, in_plane, atol=1e-12)


def test_the_cups_hold_only_by_the_friction_the_plan_counted_on(identified_plan, identified, runs):
    """The plan keeps the cups within 0.9 mu = 0.306 all along. On a tray with mu = 0.30, just
    below that, the same motion slides them by millimetres; with the scenario's 0.34 they stick."""
    _, slicker = paper_run(identified_plan, "identified", identified, plant_mu=0.30)
    assert max(runs["identified"][1]["max_cup_slip_m"]) < 1e-3
    assert max(slicker["max_cup_slip_m"]) > 5e-3


def small_plan_file(tmp_path, scenario, model):
    plan = small_plan(scenario, model, n=20, t_e=2.0)
    plan.meta["scenario"] = scenario.to_dict()
    plan.save(tmp_path / "plan.npz")
    return tmp_path / "plan.npz"


def cli(*args):
    return subprocess.run([sys.executable, "-m", "waiter_cli", *args], capture_output=True, text=True)


def test_waiter_run_writes_trace_summary_and_plots(tmp_path, scenario, model):
    plan_path = small_plan_file(tmp_path, scenario, model)
    out = tmp_path / "run"
    result = cli("run", str(plan_path), "--out", str(out), "--settle", "0.05", "--compare")
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "run.json").read_text())
    assert summary["feedforward"] == "nominal"
    assert summary["truth"]["spec"]["payload_mass_kg"] == scenario.truth.payload_mass_kg
    assert (out / "plant.urdf").read_text() == scenario.plant_urdf_text()
    assert summary["plan_on_true_robot"]["within_limits"]
    assert len(summary["max_tracking_error_rad"]) == 6 and len(summary["max_cup_slip_m"]) == 4
    assert max(summary["max_tracking_error_rad"]) < 1e-3 and summary["saturated_steps"] == 0
    with np.load(out / "run_trace.npz") as trace:
        n = len(trace["t"])
        assert trace["q"].shape == (n, 6) and trace["tau"].shape == (n, 6) and trace["tau_ff"].shape == (n, 6)
        assert trace["cups_E"].shape == (n, 4, 3)
        assert np.allclose(trace["q"][0], Trajectory.load(plan_path).q[0])
        assert np.allclose(trace["cups_E"][0], scenario.cups.positions_m, atol=1e-3)
    for name in ("run_torques.png", "run_tracking_error.png", "run_slip.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    compare = json.loads((out / "compare.json").read_text())
    assert set(compare) == {"nominal", "none"}
    assert max(compare["none"]["max_tracking_error_rad"]) > max(compare["nominal"]["max_tracking_error_rad"])
    assert not list(out.rglob(".*part*"))
    printed = json.loads(result.stdout)  # stdout is one JSON document, whatever --compare adds
    assert printed["feedforward"] == "nominal" and set(printed["compare"]) == {"none"}
    assert printed["max_cup_slip_m"] == pytest.approx(compare["nominal"]["max_cup_slip_m"], rel=1e-3)


def error_lines(stderr: str) -> list[str]:
    """stderr without PyBullet's import banner (printed by its C module, not by us)."""
    return [line for line in stderr.strip().splitlines() if not line.startswith("pybullet build time")]


def test_waiter_run_bad_input_is_one_line(tmp_path, scenario, model):
    result = cli("run", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "trajectory file not found" in result.stderr
    assert len(error_lines(result.stderr)) == 1 and "Traceback" not in result.stderr
    plan_path = small_plan_file(tmp_path, scenario, model)
    result = cli("run", str(plan_path), "--feedforward", "identified", "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "needs an identified model file" in result.stderr
    result = cli("run", str(plan_path), "--backend", "fpga", "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "unknown backend 'fpga'" in result.stderr
    assert not (tmp_path / "o" / "run.json").exists()
