"""The emulated drives driven by canopen's own master-side client, BaseNode402."""
import numpy as np
import pytest
from canopen import SdoAbortedError

from hil.master import DriveSettings
from hil.safety import SafetyError, check_setpoints
from rigs import make_rig
from waiter_env.plant.simulation import default_start


@pytest.fixture
def rig(scenario):
    rig = make_rig(scenario, default_start(scenario))
    rig.power_up()
    yield rig
    rig.close()


def test_base_node_402_walks_every_drive_to_operation_enabled_and_back(rig):
    rig.master.configure(rig.gains)
    for node, drive in zip(rig.master.nodes, rig.station.drives):
        assert node.state == "SWITCH ON DISABLED" and drive.sm.state == "SWITCH ON DISABLED"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED" and drive.sm.state == "OPERATION ENABLED"
        assert node.sdo[0x6041].raw & 0x6F == 0x27
        node.state = "SWITCH ON DISABLED"
        assert drive.sm.state == "SWITCH ON DISABLED"
    walked = [e.what for e in rig.station.events() if e.node_id == 4]
    assert walked == ["SWITCH ON DISABLED -> READY TO SWITCH ON", "READY TO SWITCH ON -> SWITCHED ON",
                      "SWITCHED ON -> OPERATION ENABLED", "OPERATION ENABLED -> SWITCH ON DISABLED"]


def test_sdo_reads_and_writes_the_object_dictionary(rig):
    node = rig.master.nodes[2]
    assert node.sdo[0x1000].raw == 0x00020192  # CiA 402 servo drive
    assert node.sdo[0x6502].raw == 0x3A5  # PP, PV, HM, CSP, CSV, CST
    node.sdo[0x6065].raw = 12345
    assert node.sdo[0x6065].raw == 12345
    assert rig.station.by_id[3].p.fe_window_rad == pytest.approx(12345e-6)
    node.sdo[0x2011].raw = 2.5
    assert node.sdo[0x2011].raw == pytest.approx(2.5)
    node.sdo[0x6060].raw = 9
    assert node.sdo[0x6061].raw == 9  # mode display follows
    with pytest.raises(SdoAbortedError):
        node.sdo.download(0x5FFF, 0, b"\x00\x00")  # no such object
    with pytest.raises(SdoAbortedError):
        node.sdo[0x6041].raw = 0  # read-only


def test_following_error_faults_the_drive_and_the_master_sees_it(rig):
    """Joint 1 told to jump 0.1 rad: the error stays beyond the 1 mrad window longer than 4 ms."""
    settings = DriveSettings(following_error_window_rad=1e-3, following_error_timeout_ms=4)
    q0 = rig.plant.q
    tau0 = rig.scenario.robot_model().gravity_torque(q0)
    rig.master.configure(rig.gains, settings)
    zero = np.zeros(6)
    rig.master.send_setpoints(q0, zero, tau0)
    rig.master.enable()
    target = q0 + np.array([0.1, 0, 0, 0, 0, 0])
    for _ in range(10):
        rig.cycle((target, zero, tau0))
    node = rig.master.nodes[0]
    assert node.state == "FAULT" and node.is_faulted()
    assert node.sdo[0x603F].raw == 0x8611
    assert [e["code"] for e in rig.master.emcy if e["node_id"] == 1] == ["0x8611"]
    # the master quick-stopped the others; they end in SWITCH ON DISABLED once stopped
    assert rig.master.stopping
    assert all(s == "SWITCH ON DISABLED" for s in rig.master.states()[1:])
    # fault reset through BaseNode402 (controlword 0x80)
    node.state = "SWITCH ON DISABLED"
    assert rig.station.by_id[1].sm.state == "SWITCH ON DISABLED" and node.sdo[0x603F].raw == 0


def test_unsafe_setpoints_are_refused_naming_sample_and_joint():
    t = np.arange(4) * 0.0004
    q, qd, tau = np.zeros((4, 6)), np.zeros((4, 6)), np.zeros((4, 6))
    qd[2, 4] = 9.0
    lim = np.ones(6)
    with pytest.raises(SafetyError, match=r"sample 2 \(t = 0.0008 s\), joint 5: velocity 9 outside \+-1 rad/s"):
        check_setpoints(t, q, qd, tau, -lim, lim, lim, lim * 10)
    tau[1, 0] = np.nan
    with pytest.raises(SafetyError, match=r"sample 1 .* joint 1: torque nan"):
        check_setpoints(t, q, qd, tau, -lim, lim, lim, lim * 10)


def test_no_drive_is_enabled_on_a_real_bus_without_real_bus(rig):
    from dataclasses import replace
    rig.master.configure(rig.gains)
    rig.link.config = replace(rig.link.config, interface="socketcan")
    from hil.master import MasterError
    with pytest.raises(MasterError, match="without --real-bus"):
        rig.master.enable()
    assert all(d.sm.state == "SWITCH ON DISABLED" for d in rig.station.drives)


def test_csv_mode_follows_the_target_velocity_and_heartbeats_flow(rig):
    """Joint 6 in CSV (0x6060 = 9 by SDO) with 0x60FF = 0.5 rad/s and the friction feed-forward
    as torque offset: the velocity loop holds the speed."""
    q0 = rig.plant.q
    w = np.array([0, 0, 0, 0, 0, 0.5])
    tau0 = rig.scenario.robot_model().inverse_dynamics(q0, w, np.zeros(6))
    rig.master.configure(rig.gains)
    zero = np.zeros(6)
    rig.master.send_setpoints(q0, zero, tau0)
    rig.master.enable()
    node = rig.master.nodes[5]
    node.sdo[0x6060].raw = 9
    node.sdo[0x60FF].raw = 500000  # 0.5 rad/s in 1e-6 rad/s
    for _ in range(150):  # 0.3 s
        rig.cycle((q0, zero, tau0))
    assert node.sdo[0x6061].raw == 9
    assert rig.plant.qd[5] == pytest.approx(0.5, abs=0.01)
    assert abs(rig.plant.qd[4]) < 1e-3  # the CSP axes hold still
    assert np.all(rig.master.heartbeats >= 2)  # 0x1017 = 100 ms: the producers run on the link's clock


def test_nmt_stop_quick_stops_an_enabled_drive_and_records_it(rig):
    """Leaving OPERATIONAL (NMT stop) takes an enabled drive into its quick stop, as an event."""
    q0 = rig.plant.q
    tau0 = rig.scenario.robot_model().gravity_torque(q0)
    rig.master.configure(rig.gains)
    rig.master.send_setpoints(q0, np.zeros(6), tau0)
    rig.master.enable()
    rig.master.nodes[1].nmt.state = "STOPPED"
    drive = rig.station.by_id[2]
    assert drive.sm.state == "QUICK STOP ACTIVE"
    assert "OPERATION ENABLED -> QUICK STOP ACTIVE" in [e.what for e in rig.station.events() if e.node_id == 2]
