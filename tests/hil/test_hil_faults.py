"""Every fault-injection case with the drive reaction CiA 402 prescribes, recorded whole."""
import can
import numpy as np
import pytest

from hil.faults import FaultSpecError, parse_fault_specs
from hil.runner import HilConfig
from rigs import make_rig
from support import gentle_plan
from waiter_env.robot.truth import TruthSpec


@pytest.fixture(scope="module")
def plan(scenario, model):
    return gentle_plan(scenario, model, t_e=0.4, ds=0.01, n=8)


def run(scenario, plan, specs, seed=0, settle_s=0.06):
    rig = make_rig(scenario, plan.q[0], HilConfig(faults=parse_fault_specs(specs, seed), settle_s=settle_s))
    rig.run_plan(plan)
    return rig


@pytest.fixture(scope="module")
def clean(scenario, plan):
    rig = run(scenario, plan, [])
    yield rig
    rig.close()


def drive(rig, node):
    return rig.station.by_id[node]


def test_clean_run_has_no_misses_and_no_faults(clean):
    assert all(d.counters.missed_cycles == 0 and d.counters.malformed == 0 for d in clean.station.drives)
    assert not [e for e in clean.station.events() if e.code]


def test_one_dropped_rpdo_is_bridged_by_extrapolation(scenario, plan, clean):
    rig = run(scenario, plan, ["drop:0x302:0.1-0.1"])
    d = drive(rig, 2)
    assert d.counters.missed_cycles == 1 and d.sm.state == "SWITCH ON DISABLED"  # normal end
    assert not [e for e in rig.station.events() if e.code]
    err = np.abs(rig.trace.arrays()["q"] - clean.trace.arrays()["q"]).max()
    assert 0 < err < 1e-4
    rig.close()


def test_fault_windows_apply_in_paced_mode_too(scenario, plan):
    """Fault windows are run-relative in paced mode as in lock-step: drive 2 misses its RPDO."""
    rig = make_rig(scenario, plan.q[0], HilConfig(faults=parse_fault_specs(["drop:0x302:0.1-0.1"], 0),
                                                  settle_s=0.06, paced=True))
    rig.run_plan(plan)
    assert drive(rig, 2).counters.missed_cycles >= 1
    rig.close()


def test_rpdos_missing_for_three_cycles_quick_stop_with_emcy_8250(scenario, plan):
    rig = run(scenario, plan, ["drop:0x303,0x403:0.1-0.108"])  # three 4 ms cycles
    d = drive(rig, 3)
    assert d.counters.missed_cycles == 3
    assert ("RPDO missing for 3 cycles", 0x8250) in [(e.what, e.code) for e in d.events]
    assert "OPERATION ENABLED -> QUICK STOP ACTIVE" in [e.what for e in d.events]
    assert "quick stop: standstill" in [e.what for e in d.events]
    assert [e["code"] for e in rig.master.emcy if e["node_id"] == 3] == ["0x8250"]
    rig.close()


def test_delayed_rpdos_arrive_a_cycle_late(scenario, plan, clean):
    rig = run(scenario, plan, ["delay:0x301,0x401:0.1-0.2:2"])
    d = drive(rig, 1)
    assert d.counters.missed_cycles == 1  # the first delayed cycle has no setpoint; then stale by one
    assert rig.faults.record.counts() == {"delay": 2 * 26}  # 0.1 .. 0.2 s at 4 ms
    lag = np.abs(rig.trace.arrays()["q"][:, 0] - clean.trace.arrays()["q"][:, 0]).max()
    assert 1e-7 < lag < 1e-3 and d.sm.state == "SWITCH ON DISABLED"
    rig.close()


def test_duplicated_frames_change_nothing(scenario, plan, clean):
    rig = run(scenario, plan, ["duplicate:0x304,0x404"])
    duplicates = rig.faults.record.counts()["duplicate"]
    assert duplicates > 200 and drive(rig, 4).counters.rpdos == drive(clean, 4).counters.rpdos + duplicates
    assert np.array_equal(rig.trace.arrays()["q"], clean.trace.arrays()["q"])
    rig.close()


def test_corrupted_position_beyond_the_limits_is_refused(scenario, plan):
    """The sign bit of the target position flipped puts it far beyond 0x607D: the drive refuses
    it (the demand does not jump to the limit), sends EMCY 0x8612 (reference limit) without a
    fault, and the master, told by the EMCY, stops every axis."""
    rig = run(scenario, plan, ["corrupt:0x305:0.1-0.12:31"], settle_s=0.5)
    d = drive(rig, 5)
    assert d.error_code == 0 and [e["code"] for e in rig.master.emcy if e["node_id"] == 5] == ["0x8612"]
    assert rig.master.stopping and all(drive(rig, n).sm.state == "SWITCH ON DISABLED" for n in (1, 2, 3, 4, 5, 6))
    rig.close()


def test_corrupted_position_faults_the_drive_by_following_error(scenario, plan):
    """Bit 20 of the target position flipped (1.05 rad off, within the limits): the following
    error outlasts 0x6066, the drive faults (EMCY 0x8611), the master stops the rest."""
    rig = run(scenario, plan, ["corrupt:0x305:0.1-0.12:20"], settle_s=0.5)
    d = drive(rig, 5)
    assert d.sm.state == "FAULT" and d.error_code == 0x8611
    assert any(e["node_id"] == 5 and e["code"] == "0x8611" for e in rig.master.emcy)
    assert rig.master.stopping
    assert all(drive(rig, n).sm.state == "SWITCH ON DISABLED" for n in (1, 2, 3, 4, 6))
    rig.close()


def test_corrupted_length_is_counted_and_ignored(scenario, plan):
    rig = run(scenario, plan, ["corrupt-length:0x306:0.1-0.1"])
    d = drive(rig, 6)
    assert d.counters.malformed == 1 and d.counters.missed_cycles == 1
    assert not [e for e in rig.station.events() if e.code]
    rig.close()


def test_a_drive_that_faults_stops_the_robot(scenario, plan):
    rig = run(scenario, plan, ["drive:2@0.1"])
    assert drive(rig, 2).sm.state == "FAULT"
    assert [e["code"] for e in rig.master.emcy if e["node_id"] == 2] == ["0x5000"]  # CiA 301 "device hardware"
    assert rig.master.stop["node_id"] == 2 and rig.master.stop["t_stop_s"] - 0.1 <= rig.config.bus.cycle_s
    assert all(drive(rig, n).sm.state == "SWITCH ON DISABLED" for n in (1, 3, 4, 5, 6))
    assert np.abs(rig.plant.qd).max() < 0.05  # ramped to standstill, the brakes hold
    rig.close()


def test_master_bus_off_makes_the_drives_quick_stop_and_the_log_keeps_it_all(scenario, plan, tmp_path):
    from hil.replay import replay_plan
    config = HilConfig(faults=parse_fault_specs(["bus-off@0.1"]), settle_s=0.06)
    result = replay_plan(scenario, plan, tmp_path, config, progress=False)
    s = result.summary
    assert s["bus_off_at_s"] == pytest.approx(0.1)
    assert {(f["node_id"], f["code"]) for f in s["drive_faults"]} >= {(n, "0x8250") for n in range(1, 7)}
    assert all(d["state"] == "SWITCH ON DISABLED" for d in s["drives"])
    log = list(can.LogReader(str(tmp_path / "hil.log")))
    emcy = [m for m in log if 0x81 <= m.arbitration_id <= 0x86 and m.data[:2] == b"\x50\x82"]
    t0 = s["bus"]["log_t0_s"]  # the log's absolute time of run time 0
    assert len(emcy) == 6 and all(m.timestamp - t0 > 0.1 for m in emcy)  # on the wire, unheard by the master
    trace = np.load(tmp_path / "hil_trace.npz")
    assert len(trace["q"]) == s["steps"] and s["master"]["syncs"] == 25  # 0 .. 0.096 s at 4 ms
    assert s["ok"] is False and "bus-off" in s["error"] and s["stop"]["bus"] == "BUS OFF"


def test_bad_fault_specs_are_one_line_errors():
    with pytest.raises(FaultSpecError, match="unknown frame fault 'explode'"):
        parse_fault_specs(["explode:0x301"])
    with pytest.raises(FaultSpecError, match="cannot parse fault spec 'drive:x@1'"):
        parse_fault_specs(["drive:x@1"])


def test_sync_loss_with_fault_reaction_setting_faults_every_drive(scenario, plan):
    from hil.master import DriveSettings
    config = HilConfig(faults=parse_fault_specs(["bus-off@0.1"]), settle_s=0.06,
                       settings=DriveSettings(loss_reaction=1))
    rig = make_rig(scenario, plan.q[0], config)
    rig.run_plan(plan)
    assert all(d.sm.state == "FAULT" and d.error_code == 0x8250 for d in rig.station.drives)
    rig.close()


def test_quick_stop_decelerates_at_0x6085(scenario):
    """Joint 6 turning at 2 rad/s is quick-stopped by the master: it slows at 0x6085 = 40 rad/s^2."""
    from hil.master import DriveSettings
    from waiter_env.plant.simulation import default_start
    q0 = default_start(scenario)
    # the drive's ramp law on a plant that is its nominal model: on the true robot its held torque
    # offset (the nominal friction) lets the axis lag the ramp
    scenario = scenario.with_truth(TruthSpec())
    rig = make_rig(scenario, q0, HilConfig(settings=DriveSettings(quick_stop_decel_rad_s2=40.0)))
    model = scenario.robot_model()
    w, T = 2.0, rig.config.bus.cycle_s

    def setpoint(t):  # accelerate smoothly to w within 0.1 s, then turn at w
        q = q0.copy()
        q[5] += w * (t - 0.05) if t > 0.1 else w * t**2 / 0.2
        qd = np.zeros(6)
        qd[5] = w if t > 0.1 else w * t / 0.1
        return q, qd, model.inverse_dynamics(q, qd, np.zeros(6))

    rig.start(setpoint(0.0), setpoint(T))
    for j in range(100):
        rig.cycle(setpoint((j + 2) * T))
    assert abs(rig.plant.qd[5] - w) < 0.05
    rig.master.nodes[5].controlword = 0x02  # quick stop
    qd = []
    for j in range(40):
        rig.cycle(setpoint((j + 102) * T))
        qd.append(rig.plant.qd[5])
    qd = np.array(qd)
    moving = qd > 0.2 * w
    slope = np.polyfit(np.arange(len(qd))[moving] * T, qd[moving], 1)[0]
    assert slope == pytest.approx(-40.0, rel=0.1)
    assert rig.station.by_id[6].sm.state == "SWITCH ON DISABLED" and abs(qd[-1]) < 0.05
    rig.close()


def test_a_silent_drive_is_caught_by_the_heartbeat_timeout(scenario, plan):
    """Drive 4's heartbeats (0x704, every 100 ms) dropped from 0.05 s: 2.5 periods later the
    master quick-stops every drive."""
    rig = run(scenario, plan, ["drop:0x704:0.05-10"], settle_s=0.1)
    assert any("heartbeat of drive 4 lost" in e["what"] for e in rig.master.events)
    t_stop = rig.master.events[0]["t_s"]
    assert 0.25 <= t_stop <= 0.26
    assert all(d.sm.state == "SWITCH ON DISABLED" for d in rig.station.drives)
    rig.close()
