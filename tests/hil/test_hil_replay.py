"""Replay through HIL in lock-step: the paper's plan, its CAN log, repeatability, paced mode, CLI."""
import json

import can
import numpy as np
import pytest

from hil.replay import replay_log, replay_plan
from hil.runner import HilConfig
from support import gentle_plan
from waiter_env.plant.backend import SimBackend


@pytest.fixture(scope="module")
def hil_run(scenario, paper_plan, tmp_path_factory):
    """The paper's time-optimal plan (the session's ``paper_plan``) through HIL in lock-step."""
    out = tmp_path_factory.mktemp("hil")
    return replay_plan(scenario, paper_plan, out, progress=False), out


@pytest.fixture(scope="module")
def direct_run(scenario, paper_plan):
    """The direct-plant run of ``waiter run`` (waiter_env.run.execute.execute_plan on the sim backend) with
    the plan's own feed-forward model (nominal, friction included): max tracking error, final slip."""
    from waiter_env.control import FeedForward
    from waiter_env.run.execute import execute_plan
    plan = paper_plan
    with SimBackend(scenario, q0=plan.q[0]) as sim:
        trace = execute_plan(plan, sim, FeedForward(scenario.robot_model()), settle_s=0.1, progress=False)
    summary = trace.summary(scenario.limits.tau_max_nm)
    return np.array(summary["max_tracking_error_rad"]), np.array(summary["final_cup_slip_m"])


def test_paper_plan_through_hil_tracks_within_twice_the_direct_run(hil_run, direct_run):
    result, _ = hil_run
    direct_err, _ = direct_run
    hil_err = np.array(result.summary["max_tracking_error_rad"])
    assert result.summary["drive_faults"] == [] and result.summary["error"] is None
    assert np.all(hil_err <= 2.0 * direct_err + 1e-6), (hil_err, direct_err)


def test_paper_plan_through_hil_cups_slip_less_than_1mm(hil_run, direct_run):
    result, _ = hil_run
    _, direct_slip = direct_run
    hil_slip = np.array(result.summary["final_cup_slip_m"])
    assert np.all(np.abs(hil_slip - direct_slip) < 2e-4), (hil_slip, direct_slip)  # HIL adds no slip
    assert np.all(hil_slip < 1e-3), hil_slip


def test_paper_plan_can_log_replays_to_an_identical_trace(scenario, hil_run, paper_plan, tmp_path):
    result, out = hil_run
    again = replay_log(scenario, out / "hil.log", tmp_path, q0=paper_plan.q[0], progress=False)
    for key in ("q", "qd", "tau_nm"):
        assert np.array_equal(again.trace[key], result.trace[key]), key
    assert again.summary["final_cup_slip_m"] == result.summary["final_cup_slip_m"]


def test_lockstep_runs_repeat_bit_for_bit(scenario, model, tmp_path):
    plan = gentle_plan(scenario, model, t_e=0.2, ds=0.005, n=8)
    from hil.bus import BusConfig
    config = HilConfig(bus=BusConfig(epoch_s=1.8e9), settle_s=0.02)  # the log's absolute times: one epoch
    a = replay_plan(scenario, plan, tmp_path / "a", config, progress=False)
    b = replay_plan(scenario, plan, tmp_path / "b", config, progress=False)
    assert np.array_equal(a.trace["q"], b.trace["q"]) and np.array_equal(a.trace["cup_slip_m"], b.trace["cup_slip_m"])
    assert (tmp_path / "a" / "hil.log").read_text() == (tmp_path / "b" / "hil.log").read_text()


def test_paced_mode_reports_jitter_and_missed_deadlines(scenario, model, tmp_path):
    plan = gentle_plan(scenario, model, t_e=0.2, ds=0.005, n=8)
    result = replay_plan(scenario, plan, tmp_path, HilConfig(paced=True, settle_s=0.02), progress=False)
    jitter = result.summary["jitter"]
    assert jitter["cycles"] == 55  # 0.22 s of 4 ms cycles
    assert 0 <= jitter["median_us"] <= jitter["p99_us"] <= jitter["max_us"]
    assert 0 <= jitter["missed_deadlines"] <= jitter["cycles"]
    back = replay_log(scenario, tmp_path / "hil.log", tmp_path / "again", HilConfig(paced=True), q0=plan.q[0],
                      progress=False)
    assert back.summary["jitter"]["cycles"] == back.summary["replayed_frames"]


def run_json_keys() -> set:
    """The keys of ``waiter run``'s run.json (from waiter_env.run.execute when it exists)."""
    keys = {"t_e_s", "steps", "max_tracking_error_rad", "max_tracking_error_in_motion_rad",
            "rms_tracking_error_rad", "max_cup_slip_m", "final_cup_slip_m", "saturated_steps",
            "max_torque_ratio", "torque_within_limit", "wall_s"}
    try:
        from waiter_env.run.execute import RunTrace
    except ImportError:
        return keys
    z = np.zeros((2, 6))
    trace = RunTrace(np.arange(2) * 4e-4, z, z, z, z, z, np.zeros((2, 1, 3)), np.zeros((2, 1)), np.zeros(2, bool), 4e-4)
    return set(trace.summary(np.ones(6)))


def test_cli_replay_writes_trace_summary_and_asc_log(scenario, model, tmp_path):
    from waiter_cli import main
    plan = gentle_plan(scenario, model, t_e=0.5, ds=0.005, n=8).bind(scenario)  # cups stick: 0.6 m/s^2
    plan.save(tmp_path / "plan.npz")
    rc = main(["hil", "replay", str(tmp_path / "plan.npz"), "--out", str(tmp_path / "out"),
               "--can-log", str(tmp_path / "out" / "bus.asc"), "--fault", "drop:0x301:0.1-0.1",
               "--feedforward", "nominal"])
    assert rc == 0
    summary = json.loads((tmp_path / "out" / "hil.json").read_text())
    assert run_json_keys() | {"bus", "frames", "drive_faults"} <= set(summary)
    assert summary["faults_injected"] == {"drop": 1}
    assert summary["truth"]["links"]["tray"]["mass_kg"] == pytest.approx(1.5 + scenario.truth.payload_mass_kg)
    assert (tmp_path / "out" / "plant.urdf").read_text() == scenario.plant_urdf_text()
    assert len(summary["max_cup_sink_m"]) == 0 or min(summary["max_cup_sink_m"]) >= 0
    frames = list(can.LogReader(str(tmp_path / "out" / "bus.asc")))
    assert len(frames) == summary["frames"]["on_wire"]
    assert np.load(tmp_path / "out" / "hil_trace.npz")["q"].shape == (summary["steps"], 6)
    assert main(["hil", "replay", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x")]) == 2
