"""The drive emulators against CiA 301 / CiA 402 (issue 15, items 7-12), driven by canopen's own
client side (``BaseNode402``, its SDO client, NMT master and SYNC producer) on the master side of
a ``Link``: no project master. Each drive's axis is a rigid inertia integrated here."""
import logging
import struct

import can
import numpy as np
import pytest
from canopen import SdoAbortedError, SdoCommunicationError
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil import cia402
from hil.bus import BusConfig, Link
from hil.drive import DriveStation
from hil.drive.node import (ABORT_INCOMPATIBLE, ABORT_MAX_BELOW_MIN, ABORT_NO_SUBINDEX, ABORT_NOT_IN_OD,
                            ABORT_NOT_MAPPABLE, ABORT_PDO_LENGTH, ABORT_UNSUPPORTED_ACCESS, ABORT_VALUE_HIGH,
                            ABORT_VALUE_LOW, ABORT_VALUE_RANGE)
from hil.units import (EMCY_DRIVE_HARDWARE, EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT, EMCY_SYNC, object_dictionaries)
from waiter_env.control import CascadedPDGains

IDS = (1, 2, 3, 4, 5, 6)
DT = 4e-4
CYCLE_STEPS = 5  # the 2 ms default of 0x60C2
INERTIA = 0.5
ODS = object_dictionaries(IDS)
MASTER_ID = 0x7F


class Bench:
    """Six drives on a lock-step link, canopen's BaseNode402 per drive on the master side."""

    def __init__(self, ids=IDS):
        self.t = 0.0
        self.link = Link(BusConfig(), self.now)
        self.station = DriveStation(self.link, ids, DT, np.zeros(len(ids)), self.now, ODS)
        self.net = self.link.network("master")
        self.nodes = {n: self.net.add_node(BaseNode402(n, ODS[n])) for n in ids}
        self.q, self.qd = np.zeros(len(ids)), np.zeros(len(ids))
        self.station.boot()

    def now(self) -> float:
        return self.t

    def drive(self, n):
        return self.station.by_id[n]

    def steps(self, n: int) -> None:
        for _ in range(n):
            tau = self.station.step(self.q, self.qd)
            self.qd = self.qd + tau / INERTIA * DT
            self.q = self.q + self.qd * DT
            self.t += DT
            self.link.tick()

    def cycle(self, targets=None, sync=True, syncs=1) -> None:
        """The master's bus cycle: the setpoints (target positions, rad) of each node, SYNC, the loops."""
        for n, target in (targets or {}).items():
            node = self.nodes[n]
            node.rpdo[2][0x607A].raw = int(round(target * 1e6))
            node.rpdo[2][0x60B1].raw = 0
            node.rpdo[3][0x60B2].raw = 0
            node.rpdo[2].transmit()
            node.rpdo[3].transmit()
        for _ in range(syncs if sync else 0):
            self.net.sync.transmit()
        self.steps(CYCLE_STEPS)

    def frames(self, cob_id: int) -> list:
        return [m for m in self.link.record if m.arbitration_id == cob_id]

    def configure(self, n: int, upload: bool = True) -> BaseNode402:
        """Gains by SDO, the PDO set-up read back, the 402 state machine: as a master would."""
        node = self.nodes[n]
        g = CascadedPDGains.from_inertia([INERTIA], bandwidth_rad_s=100.0)
        node.sdo[0x2010].raw = float(g.kp_pos_1_s[0])
        node.sdo[0x2011].raw = float(g.kv_nm_s_rad[0])
        node.sdo[0x2014].raw = INERTIA
        node.sdo[0x1006].raw = 2000
        if upload:
            node.setup_402_state_machine(read_pdos=True)
        else:  # the drive is at its EDS defaults: take the PDO set-up from the EDS, no SDO
            node.pdo.read(from_od=True)
            node.setup_402_state_machine(read_pdos=False)
        return node

    def enable(self, *ids, upload=True) -> None:
        for n in ids:
            self.configure(n, upload)
        self.net.nmt.state = "OPERATIONAL"
        for n in ids:
            self.cycle({n: float(self.q[IDS.index(n)])})
            self.nodes[n].state = "OPERATION ENABLED"
        for _ in range(3):
            self.cycle({n: float(self.q[IDS.index(n)]) for n in ids})


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.link.close()


def abort_code(fn) -> int:
    with pytest.raises(SdoAbortedError) as info:
        fn()
    return info.value.code


def write(node, index, sub, value):
    var = node.sdo[index] if sub is None else node.sdo[index][sub]

    def go():
        var.raw = value
    return go


# --- item 7: value ranges ------------------------------------------------------------------------
@pytest.mark.parametrize("index, sub, value, code", [
    (0x6060, None, 99, ABORT_VALUE_RANGE),   # no such mode (0x6502 lists 1, 3, 6, 8, 9, 10)
    (0x6060, None, 2, ABORT_VALUE_RANGE),
    (0x605A, None, 99, ABORT_VALUE_RANGE),
    (0x605A, None, 3, ABORT_VALUE_RANGE),    # current-limit quick stop: not emulated
    (0x605E, None, 3, ABORT_VALUE_RANGE),
    (0x6076, None, 0, ABORT_VALUE_LOW),      # rated torque 0 would divide by zero
    (0x6085, None, 0, ABORT_VALUE_LOW),      # a quick stop that never decelerates
    (0x60C2, 2, 10, ABORT_VALUE_HIGH),       # 10^10 s interpolation period
    (0x60C2, 2, -7, ABORT_VALUE_LOW),
    (0x2020, None, 0, ABORT_VALUE_LOW),
    (0x2021, None, 2, ABORT_VALUE_HIGH),
    (0x6007, None, 4, ABORT_VALUE_HIGH),
    (0x2011, None, -1.0, ABORT_VALUE_LOW),
    (0x2011, None, float("nan"), ABORT_VALUE_RANGE),
    (0x2010, None, float("inf"), ABORT_VALUE_RANGE),
    (0x1800, 6, 241, ABORT_VALUE_HIGH),      # SYNC start value 0-240
])
def test_out_of_range_values_are_refused_and_leave_the_value(bench, index, sub, value, code):
    node = bench.nodes[2]
    var = node.sdo[index] if sub is None else node.sdo[index][sub]
    before = var.raw
    assert abort_code(write(node, index, sub, value)) == code
    assert var.raw == before


def test_refused_values_leave_the_drive_working(bench):
    node = bench.nodes[3]
    assert abort_code(write(node, 0x6076, None, 0)) == ABORT_VALUE_LOW
    assert isinstance(node.sdo[0x6077].raw, int)  # no ZeroDivisionError, no abort 0x08000000
    assert abort_code(write(node, 0x60C2, 2, 10)) == ABORT_VALUE_HIGH
    assert bench.drive(3)._steps_per_cycle == CYCLE_STEPS
    assert abort_code(write(node, 0x6060, None, 99)) == ABORT_VALUE_RANGE
    assert node.sdo[0x6060].raw == node.sdo[0x6061].raw == cia402.MODE_CSP
    node.sdo[0x607D][2].raw = 1_000_000
    assert abort_code(write(node, 0x607D, 1, 2_000_000)) == ABORT_MAX_BELOW_MIN
    node.sdo[0x60C2][1].raw = 4  # 4 ms: taken at once
    assert bench.drive(3)._steps_per_cycle == 10


# --- item 8: sub-indices -------------------------------------------------------------------------
def test_sub_indices_that_do_not_exist_are_refused(bench):
    node = bench.nodes[1]
    node.sdo[0x2011].raw = 150.0
    with pytest.raises(SdoAbortedError) as info:
        node.sdo.download(0x2011, 3, struct.pack("<f", 1e6))  # 0x2011 is a VAR
    assert info.value.code == ABORT_NO_SUBINDEX
    assert node.sdo[0x2011].raw == 150.0 and bench.drive(1).p.gains[0x2011] == 150.0
    with pytest.raises(SdoAbortedError) as info:
        node.sdo.upload(0x2011, 3)
    assert info.value.code == ABORT_NO_SUBINDEX
    with pytest.raises(SdoAbortedError) as info:
        node.sdo.download(0x1400, 3, b"\x00\x00")  # RPDO comm: no inhibit time
    assert info.value.code == ABORT_NO_SUBINDEX
    with pytest.raises(SdoAbortedError) as info:
        node.sdo.download(0x5FFF, 0, b"\x00")
    assert info.value.code == ABORT_NOT_IN_OD


# --- item 9: PDO parameters ----------------------------------------------------------------------
def test_a_valid_pdo_keeps_its_mapping_and_cob_id(bench):
    node = bench.nodes[2]
    rpdo1_map, rpdo1_com = node.sdo[0x1600], node.sdo[0x1400]
    assert abort_code(write(node, 0x1600, 0, 0)) == ABORT_UNSUPPORTED_ACCESS  # CiA 301: destroy first
    assert abort_code(write(node, 0x1600, 1, 0x60600008)) == ABORT_UNSUPPORTED_ACCESS
    assert abort_code(write(node, 0x1400, 1, 0x212)) == ABORT_VALUE_RANGE  # CAN-ID of a valid PDO
    assert rpdo1_map[0].raw == 1 and rpdo1_map[1].raw == 0x60400010 and rpdo1_com[1].raw == 0x202
    rpdo1_com[1].raw = 0x80000202  # invalid: now the mapping may change, once sub-index 0 is 0
    assert abort_code(write(node, 0x1600, 2, 0x60600008)) == ABORT_UNSUPPORTED_ACCESS
    rpdo1_map[0].raw = 0
    rpdo1_map[2].raw = 0x60600008
    rpdo1_map[0].raw = 2
    rpdo1_com[1].raw = 0x202


@pytest.mark.parametrize("entry, code", [
    (0x5FFF0010, ABORT_NOT_IN_OD),       # no such object
    (0x607D0320, ABORT_NOT_IN_OD),       # no such sub-index
    (0x60410010, ABORT_NOT_MAPPABLE),    # statusword is read-only: not into an RPDO
    (0x60650020, ABORT_NOT_MAPPABLE),    # PDOMapping=0
    (0x60400008, ABORT_INCOMPATIBLE),    # 8 of the controlword's 16 bits
])
def test_rpdo_mapping_entries_are_checked(bench, entry, code):
    node = bench.nodes[4]
    node.sdo[0x1401][1].raw = 0x80000304
    node.sdo[0x1601][0].raw = 0
    assert abort_code(write(node, 0x1601, 1, entry)) == code
    assert node.sdo[0x1601][1].raw == 0x607A0020


def test_mapping_length_and_count_are_checked_when_sub_index_0_is_written(bench):
    node = bench.nodes[4]
    node.sdo[0x1401][1].raw = 0x80000304
    node.sdo[0x1601][0].raw = 0
    assert abort_code(write(node, 0x1601, 0, 9)) == ABORT_PDO_LENGTH  # 8 entries at most
    node.sdo[0x1601][3].raw = 0x60400010  # 32 + 32 + 16 bits
    assert abort_code(write(node, 0x1601, 0, 3)) == ABORT_PDO_LENGTH
    assert node.sdo[0x1601][0].raw == 0
    node.sdo[0x1601][0].raw = 2
    # statusword into a TPDO is fine
    node.sdo[0x1800][1].raw = 0x80000184
    node.sdo[0x1A00][0].raw = 0
    node.sdo[0x1A00][2].raw = 0x60610008
    node.sdo[0x1A00][0].raw = 2


@pytest.mark.parametrize("cob_id", [0x000, 0x050, 0x080, 0x100 + 0x20, 0x585, 0x604, 0x6E5, 0x705, 0x7FF,
                                    0x20000185, 0x1234])
def test_a_pdo_cannot_take_a_restricted_or_extended_can_id(bench, cob_id):
    node = bench.nodes[5]
    node.sdo[0x1800][1].raw = 0x80000185
    assert abort_code(write(node, 0x1800, 1, cob_id)) == ABORT_VALUE_RANGE
    assert node.sdo[0x1800][1].raw == 0x80000185
    node.sdo[0x1800][1].raw = 0x1A5  # an unrestricted one is fine


def test_reserved_transmission_types_and_inhibit_time_of_a_valid_pdo_are_refused(bench):
    node = bench.nodes[5]
    assert abort_code(write(node, 0x1800, 2, 241)) == ABORT_VALUE_RANGE
    assert abort_code(write(node, 0x1400, 2, 252)) == ABORT_VALUE_RANGE
    assert abort_code(write(node, 0x1800, 3, 10)) == ABORT_VALUE_RANGE  # TPDO1 is valid
    node.sdo[0x1800][1].raw = 0x80000185
    node.sdo[0x1800][3].raw = 10


def test_canopen_pdo_save_reconfigures_a_running_drive(bench):
    """canopen's own PdoMap.save (destroy, clear, map, count, create) on TPDO3 in OPERATIONAL:
    the new TPDO carries the mode display and is sent at once on the SYNC."""
    node = bench.nodes[6]
    node.tpdo.read()
    bench.net.nmt.state = "OPERATIONAL"
    tpdo3 = node.tpdo[3]
    tpdo3.clear()
    tpdo3.add_variable(0x6061)
    tpdo3.add_variable(0x6041)
    tpdo3.trans_type = 1
    tpdo3.enabled = True
    tpdo3.save()
    bench.cycle()
    frames = bench.frames(0x386)
    assert len(frames) == 1 and frames[0].data[0] == cia402.MODE_CSP and len(frames[0].data) == 3


# --- item 10: one bad node never blocks the station -------------------------------------------------
def test_a_drive_whose_callback_fails_does_not_stop_the_broadcast(bench):
    """Drive 1's stored mapping is corrupt (8 of the statusword's 16 bits, as from a bad
    non-volatile memory): its NMT start fails, and drives 2-6 still start."""
    d1 = bench.drive(1)
    d1.node.data_store[0x1A00] = {0: b"\x01", 1: struct.pack("<I", 0x60410008)}
    bench.net.nmt.state = "OPERATIONAL"
    assert all(bench.drive(n).node.nmt.state == "OPERATIONAL" for n in IDS)
    assert [len(bench.frames(0x180 + n)) for n in IDS] == [0, 1, 1, 1, 1, 1]  # their statuswords
    assert d1.counters.malformed == 1
    assert any("frame 0x000" in e.what and "ValueError" in e.what for e in d1.events)


@pytest.fixture(scope="module")
def twins():
    """Two identical stations (cleared between examples by rebuilding, cheap with shared ODs)."""
    return Bench


TO_DRIVE_1 = st.one_of(
    st.tuples(st.just(0x601), st.binary(min_size=8, max_size=8)),
    st.tuples(st.just(0x601), st.tuples(st.sampled_from([0x23, 0x2B, 0x2F, 0x40]),
                                        st.sampled_from([0x1400, 0x1600, 0x1800, 0x1A00, 0x6040, 0x6060, 0x1017,
                                                         0x1016, 0x2011, 0x60C2, 0x6076]),
                                        st.integers(0, 8), st.binary(min_size=4, max_size=4)).map(
        lambda c: struct.pack("<BHB", *c[:3]) + c[3])),
    st.tuples(st.just(0x000), st.tuples(st.sampled_from([1, 2, 0x80, 0x81, 0x82, 7]), st.just(1)).map(bytes)),
    st.tuples(st.sampled_from([0x201, 0x301, 0x401, 0x701]), st.binary(max_size=8)),
)


def _behaviour(b: Bench, n: int):
    d = b.drive(n)
    counters = d.counters.as_dict()
    counters.pop("unknown_cob_id")  # the station's count of frames nobody hears, kept on every drive
    return (d.sm.state, d.sm.statusword, d.mode, d.error_code, d.node.nmt.state, d.tau_nm, d.q_rad,
            {i: dict(s) for i, s in d.node.data_store.items()}, counters)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(script=st.lists(st.one_of(TO_DRIVE_1, st.just("cycle")), min_size=1, max_size=30))
def test_random_frames_to_one_drive_never_change_the_other_five(twins, script):
    records = []
    handler = logging.Handler(logging.ERROR)
    handler.emit = records.append
    logging.getLogger("canopen").addHandler(handler)
    try:
        fuzzed, clean = twins(), twins()
        for b in (fuzzed, clean):
            b.enable(2, 3, 4, 5, 6, upload=False)
        others = (2, 3, 4, 5, 6)
        targets = {n: 0.001 * n for n in others}
        for item in script:
            if item == "cycle":
                for b in (fuzzed, clean):
                    b.cycle(targets)
            else:
                cob_id, data = item
                fuzzed.link.inject(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
            for n in others:
                assert _behaviour(fuzzed, n) == _behaviour(clean, n), (n, item)
        for b in (fuzzed, clean):
            b.cycle(targets)
        assert [_behaviour(fuzzed, n) for n in others] == [_behaviour(clean, n) for n in others]
        assert not [r for r in records if r.exc_info], [r.getMessage() for r in records]  # no traceback
        fuzzed.link.close()
        clean.link.close()
    finally:
        logging.getLogger("canopen").removeHandler(handler)


# --- item 11: NMT ----------------------------------------------------------------------------------
def test_no_sdo_in_stopped(bench):
    node = bench.nodes[2]
    node.sdo.RESPONSE_TIMEOUT = 0.01
    node.nmt.state = "STOPPED"
    n = len(bench.frames(0x582))
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(0x1000, 0)
    assert len(bench.frames(0x582)) == n
    node.nmt.state = "PRE-OPERATIONAL"
    assert node.sdo[0x1000].raw == 0x00020192


def test_reset_node_boots_to_pre_operational_with_power_on_values(bench):
    node, drive = bench.nodes[3], bench.drive(3)
    bench.enable(3)
    node.sdo[0x6065].raw = 1234
    node.sdo[0x1017].raw = 50
    assert drive.p.fe_window_rad == pytest.approx(1234e-6)
    boot_ups = len([m for m in bench.frames(0x703) if m.data == b"\x00"])
    node.nmt.state = "RESET"
    assert len([m for m in bench.frames(0x703) if m.data == b"\x00"]) == boot_ups + 1
    assert drive.node.nmt.state == "PRE-OPERATIONAL" and node.nmt.state == "PRE-OPERATIONAL"
    assert drive.sm.state == "SWITCH ON DISABLED"
    assert node.sdo[0x6065].raw == 50000 and node.sdo[0x1017].raw == 0 and node.sdo[0x2011].raw == 0.0
    assert drive.p.fe_window_rad == pytest.approx(0.05) and drive.p.gains[0x2011] == 0.0
    n = len(bench.frames(0x703))
    bench.steps(500)  # 0.2 s: the heartbeat producer is off again (0x1017 = 0)
    assert len(bench.frames(0x703)) == n


def test_reset_communication_restores_only_the_communication_area(bench):
    node, drive = bench.nodes[4], bench.drive(4)
    node.sdo[0x6065].raw = 1234
    node.sdo[0x1017].raw = 50
    node.sdo[0x1800][1].raw = 0x80000184
    node.sdo[0x1800][2].raw = 1
    node.nmt.state = "RESET COMMUNICATION"
    assert [m.data for m in bench.frames(0x704)][-1] == b"\x00"
    assert drive.node.nmt.state == "PRE-OPERATIONAL"
    assert node.sdo[0x1800][1].raw == 0x184 and node.sdo[0x1800][2].raw == 255 and node.sdo[0x1017].raw == 0
    assert node.sdo[0x6065].raw == 1234 and drive.p.fe_window_rad == pytest.approx(1234e-6)


# --- item 12: CiA 402 and EMCY ---------------------------------------------------------------------
def test_tpdo_event_timer_and_a_mode_change_reach_base_node_402(bench):
    node = bench.nodes[2]
    node.tpdo.read()
    tpdo1 = node.tpdo[1]
    tpdo1.clear()
    tpdo1.add_variable(0x6041)
    tpdo1.add_variable(0x6061)
    tpdo1.trans_type = 255
    tpdo1.event_timer = 10
    tpdo1.save()
    node.setup_402_state_machine(read_pdos=True)
    bench.net.nmt.state = "OPERATIONAL"
    n0 = len(bench.frames(0x182))
    bench.steps(250)  # 100 ms
    assert len(bench.frames(0x182)) - n0 == 10
    node.sdo[0x6060].raw = cia402.MODE_CSV
    assert bench.frames(0x182)[-1].data[2] == cia402.MODE_CSV
    # BaseNode402.op_mode waits (wall clock) for this periodic TPDO: test_hil_basenode402.py
    assert node.tpdo_values[0x6061] == cia402.MODE_CSV


def test_inhibit_time_holds_back_an_event_tpdo(bench):
    node = bench.nodes[2]
    node.sdo[0x1800][1].raw = 0x80000182
    node.sdo[0x1800][3].raw = 200  # 20 ms
    node.sdo[0x1800][1].raw = 0x182
    bench.configure(2)
    bench.net.nmt.state = "OPERATIONAL"
    n0 = len(bench.frames(0x182))
    node.controlword = 0x06  # two state changes within 20 ms: the second waits
    node.controlword = 0x07
    assert len(bench.frames(0x182)) == n0
    bench.steps(49)
    assert len(bench.frames(0x182)) == n0
    bench.steps(2)
    assert len(bench.frames(0x182)) == n0 + 1 and bench.frames(0x182)[-1].data[0] & 0x6F == 0x23


def test_statusword_bits_10_12_and_the_warning_in_csp(bench):
    bench.enable(2)
    drive = bench.drive(2)
    sw = drive.sm.statusword
    assert sw & 0x6F == 0x27 and sw & cia402.DRIVE_FOLLOWS and sw & cia402.TARGET_REACHED
    assert not sw & cia402.WARNING
    for k in range(10):  # moving: follows, target not reached
        bench.cycle({2: 0.002 * (k + 1)})
    sw = drive.sm.statusword
    assert sw & cia402.DRIVE_FOLLOWS and not sw & cia402.TARGET_REACHED
    bench.cycle({}, sync=True)  # one cycle without setpoints: extrapolated, a warning
    sw = drive.sm.statusword
    assert sw & cia402.WARNING and not sw & cia402.DRIVE_FOLLOWS and drive.sm.state == "OPERATION ENABLED"
    for _ in range(100):
        bench.cycle({2: 0.022})
    sw = drive.sm.statusword
    assert sw & cia402.TARGET_REACHED and sw & cia402.DRIVE_FOLLOWS and not sw & cia402.WARNING
    assert bench.nodes[2].tpdo_values[0x6041] == sw  # every change went out in TPDO1


def test_comm_loss_error_clears_with_emcy_0000_on_re_enable(bench):
    bench.enable(2)
    node, drive = bench.nodes[2], bench.drive(2)
    for _ in range(4):
        bench.cycle(sync=False)
    assert node.emcy.log[-1].code == EMCY_RPDO_TIMEOUT
    assert node.sdo[0x603F].raw == EMCY_RPDO_TIMEOUT and node.sdo[0x1001].raw == 0x11
    assert drive.sm.statusword & cia402.WARNING
    for _ in range(50):
        bench.cycle({2: float(bench.q[1])})
    assert drive.sm.state == "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    assert node.sdo[0x603F].raw == 0 and node.sdo[0x1001].raw == 0
    assert node.emcy.log[-1].code == 0 and node.emcy.active == []
    bench.cycle({2: float(bench.q[1])})
    assert not drive.sm.statusword & cia402.WARNING


@pytest.mark.parametrize("reaction, end", [(3, "SWITCH ON DISABLED"), (1, "FAULT"), (2, "SWITCH ON DISABLED")])
def test_heartbeat_consumer_catches_a_silent_master(bench, reaction, end):
    node, drive = bench.nodes[2], bench.drive(2)
    node.sdo[0x1016][1].raw = MASTER_ID << 16 | 50
    assert abort_code(write(node, 0x1016, 2, MASTER_ID << 16 | 80)) == ABORT_INCOMPATIBLE  # one node twice
    node.sdo[0x6007].raw = reaction
    bench.enable(2)
    for _ in range(40):  # the master's heartbeat every 20 ms
        if round(bench.t / DT) % 50 == 0:
            bench.net.send_message(0x700 + MASTER_ID, [5])
        bench.cycle({2: float(bench.q[1])})
    assert drive.sm.state == "OPERATION ENABLED" and not node.emcy.log
    bench.net.send_message(0x700 + MASTER_ID, [5])
    t_last = bench.t
    while drive.error_code == 0 and bench.t < t_last + 0.2:
        bench.cycle({2: float(bench.q[1])})
    assert bench.t - t_last == pytest.approx(0.05, abs=2.1e-3)
    assert node.emcy.log[-1].code == EMCY_HEARTBEAT and node.sdo[0x603F].raw == EMCY_HEARTBEAT
    for _ in range(100):
        bench.cycle({2: float(bench.q[1])})
    assert drive.sm.state == end


def test_duplicated_sync_is_ignored_with_one_emcy(bench):
    """Every SYNC sent twice (0x1006 = 2 ms): the copies are ignored, the axis moves exactly as
    without them, one EMCY 0x8700 and the warning bit tell the master."""
    single = Bench()
    for b, syncs in ((bench, 2), (single, 1)):
        b.enable(2)
        for k in range(20):
            b.cycle({2: 0.001 * k}, syncs=syncs)
    node, drive = bench.nodes[2], bench.drive(2)
    assert drive.counters.early_syncs == 20 and drive.counters.missed_cycles == 0
    assert [e.code for e in node.emcy.log] == [EMCY_SYNC] and node.sdo[0x603F].raw == EMCY_SYNC
    assert drive.sm.state == "OPERATION ENABLED" and drive.sm.statusword & cia402.WARNING
    assert bench.q[1] == single.q[1] and single.drive(2).counters.early_syncs == 0
    single.link.close()


def test_emcy_codes_are_the_standards(bench):
    bench.enable(2)
    bench.drive(2).inject_fault()
    entry = bench.nodes[2].emcy.log[-1]
    assert entry.code == EMCY_DRIVE_HARDWARE == 0x5000 and entry.get_desc() == "Device Hardware"
    assert entry.register & 0x01
    for code, desc in ((EMCY_HEARTBEAT, "Monitoring"), (EMCY_RPDO_TIMEOUT, "Monitoring"), (EMCY_SYNC, "Monitoring")):
        assert EmcyError(code, 0, b"", 0).get_desc() == desc


def test_an_sdo_segment_without_a_transfer_is_aborted_not_a_traceback(bench):
    """canopen's SdoServer alone would fail on its empty buffer (AttributeError, abort 0x08000000)."""
    for request in (b"\x00" + bytes(7), b"\x60" + bytes(7)):  # segment download, segment upload
        bench.link.inject(can.Message(arbitration_id=0x602, data=request, is_extended_id=False))
        reply = bench.frames(0x582)[-1].data
        assert reply[0] == 0x80 and struct.unpack_from("<I", reply, 4)[0] == 0x05040001
    assert bench.nodes[2].sdo[0x1000].raw == 0x00020192  # and the server still answers
