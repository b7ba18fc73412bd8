"""CiA 402's profile modes (PP, PV, HM) and the software position limits on the drive emulators,
driven by canopen's ``BaseNode402`` and its SDO client on the master side of a lock-step ``Link``
(no project master); each axis is a rigid inertia integrated here. The user's regime: the 400 us
loop, a 2 ms bus cycle, the default watchdog. Bad input: every SDO write outside a new object's
range is aborted with CiA 301's code."""
import math

import numpy as np
import pytest
from canopen import SdoAbortedError
from canopen.profiles.p402 import BaseNode402

from hil import cia402
from hil.bus import BusConfig, Link
from hil.drive import DriveStation
from hil.drive.node import ABORT_VALUE_HIGH, ABORT_VALUE_LOW, ABORT_VALUE_RANGE
from hil.drive.profiles import EMCY_REFERENCE_LIMIT
from hil.units import object_dictionaries
from waiter_env.control import CascadedPDGains

IDS = (1, 2)
DT = 4e-4
INERTIA = 0.5
ODS = object_dictionaries(IDS)
UNIT = 1e-6
TARGET_REACHED, LIMIT, ACK, ERROR = 0x400, 0x800, 0x1000, 0x2000


class Bench:
    """Two drives on a lock-step link; canopen's BaseNode402 on the master side; SYNC every 2 ms."""

    def __init__(self):
        self.t = 0.0
        self.link = Link(BusConfig(), lambda: self.t)
        self.station = DriveStation(self.link, IDS, DT, np.zeros(len(IDS)), lambda: self.t, ODS)
        self.net = self.link.network("master")
        self.nodes = {n: self.net.add_node(BaseNode402(n, ODS[n])) for n in IDS}
        self.q, self.qd = np.zeros(len(IDS)), np.zeros(len(IDS))
        self.each_cycle = None  # the master's cyclic setpoints, before SYNC
        self.station.boot()
        self.emcy = {n: [] for n in IDS}
        for n, node in self.nodes.items():
            node.emcy.add_callback(lambda e, n=n: self.emcy[n].append(e.code))
            self._configure(node)
        self.net.nmt.state = "OPERATIONAL"
        self.run(0.01)

    def _configure(self, node) -> None:
        g = CascadedPDGains.from_inertia([INERTIA], bandwidth_rad_s=100.0)
        node.sdo[0x2010].raw = float(g.kp_pos_1_s[0])
        node.sdo[0x2011].raw = float(g.kv_nm_s_rad[0])
        node.sdo[0x2014].raw = INERTIA
        node.sdo[0x607D][1].raw = -1_000_000  # +-1 rad
        node.sdo[0x607D][2].raw = 1_000_000
        node.tpdo.read()
        node.rpdo.read()
        for pdo in list(node.rpdo.values()) + list(node.tpdo.values()):
            pdo.clear()
            pdo.enabled = False
        for pdo, objects, trans_type in ((node.tpdo[1], (0x6041, 0x6061), 255), (node.tpdo[2], (0x6064, 0x606C), 1),
                                         (node.rpdo[1], (0x6040,), 255), (node.rpdo[2], (0x607A, 0x60B1), 1)):
            for index in objects:
                pdo.add_variable(index)
            pdo.trans_type = trans_type
            pdo.enabled = True
        node.rpdo.save()
        node.tpdo.save()
        node.setup_402_state_machine(read_pdos=False)

    def run(self, seconds: float, sync: bool = True, each_cycle=None) -> None:
        each_cycle = each_cycle or self.each_cycle
        for k in range(int(round(seconds / DT))):
            if k % 5 == 0:
                if each_cycle is not None:
                    each_cycle()
                if sync:
                    self.net.sync.transmit()
            tau = self.station.step(self.q, self.qd)
            self.qd = self.qd + tau / INERTIA * DT
            self.q = self.q + self.qd * DT
            self.t += DT
            self.link.tick()

    def sw(self, n: int = 1) -> int:
        return self.station.by_id[n].sm.statusword

    def enable(self, n: int, mode: int) -> None:
        node = self.nodes[n]
        node.sdo[0x6060].raw = mode
        for cw in (0x06, 0x07, 0x0F):
            node.controlword = cw
            self.run(0.004)
        assert self.station.by_id[n].sm.state == cia402.OPERATION_ENABLED

    def until(self, predicate, timeout_s: float) -> float:
        """Run until ``predicate()``; the time it took (s), or inf."""
        t0 = self.t
        while self.t - t0 < timeout_s:
            if predicate():
                return self.t - t0
            self.run(0.002)
        return math.inf


@pytest.fixture
def bench():
    return Bench()


def trapezoid_s(d: float, v: float, a: float) -> float:
    return 2 * math.sqrt(d / a) if d < v * v / a else d / v + v / a


def test_supported_modes_advertised(bench):
    node = bench.nodes[1]
    assert node.sdo[0x6502].raw == 0x3A5  # PP, PV, HM, CSP, CSV, CST
    for mode in ("PROFILED POSITION", "PROFILED VELOCITY", "HOMING", "CYCLIC SYNCHRONOUS POSITION"):
        assert node.is_op_mode_supported(mode)


@pytest.mark.parametrize("distance, v, a", [(0.1, 0.5, 2.0), (0.4, 0.5, 2.0), (-0.3, 1.0, 4.0)])
def test_pp_trapezoid_within_its_time(bench, distance, v, a):
    """A move at 0x6081 / 0x6083-0x6084: set-point acknowledged, target reached within 25 % of the
    trapezoid's (or triangle's) time, the final position within 1 mrad, the ramps never beyond a."""
    node = bench.nodes[1]
    bench.enable(1, 1)
    node.sdo[0x6081].raw = int(v / UNIT)
    node.sdo[0x6083].raw = node.sdo[0x6084].raw = int(a / UNIT)
    target = node.sdo[0x6064].raw + int(distance / UNIT)
    node.sdo[0x607A].raw = target
    node.controlword = 0x1F
    assert bench.sw() & ACK and not bench.sw() & TARGET_REACHED
    node.controlword = 0x0F
    assert not bench.sw() & ACK  # the handshake
    drive = bench.station.by_id[1]
    vel, t0 = [], bench.t
    took = bench.until(lambda: (vel.append(drive.profile.vel_rad_s), bench.sw() & TARGET_REACHED)[1], 3.0)
    assert took <= 1.25 * trapezoid_s(abs(distance), v, a), (took, trapezoid_s(abs(distance), v, a))
    assert abs(bench.q[0] - target * UNIT) <= 1e-3 and not bench.emcy[1]
    assert max(abs(x) for x in vel) <= v + 1e-9
    dv = np.abs(np.diff(vel))  # sampled every 2 ms: a trapezoid's ramps, then rest on the target
    assert dv[:-1].max() <= a * 0.002 * (1 + 1e-9) and dv[-1] <= a * (0.002 + 4 * DT)
    assert bench.t - t0 >= trapezoid_s(abs(distance), v, a) * 0.95


def test_pp_relative_buffered_and_immediate(bench):
    """Bit 6 relative to the last target; without bit 5 a second set-point waits for the first
    move's end (acknowledged while buffered); with bit 5 it replaces the move at once."""
    node, drive = bench.nodes[1], bench.station.by_id[1]
    bench.enable(1, 1)
    node.sdo[0x6081].raw, node.sdo[0x6083].raw, node.sdo[0x6084].raw = 500_000, 2_000_000, 2_000_000
    node.sdo[0x607A].raw = 100_000
    node.controlword = 0x1F
    node.controlword = 0x0F
    bench.run(0.05)
    node.sdo[0x607A].raw = 50_000
    node.controlword = 0x5F  # relative, buffered
    node.controlword = 0x4F
    assert bench.sw() & ACK  # the buffer is full: still acknowledged
    assert bench.until(lambda: bench.sw() & TARGET_REACHED, 3.0) < 3.0
    assert abs(bench.q[0] - 0.15) <= 1e-3  # 0.1 then + 0.05
    node.sdo[0x607A].raw = 400_000
    node.controlword = 0x1F
    node.controlword = 0x0F
    bench.run(0.2)
    node.sdo[0x607A].raw = 0
    node.controlword = 0x3F  # change set immediately: turns back before 0.4
    node.controlword = 0x0F
    assert bench.until(lambda: bench.sw() & TARGET_REACHED, 3.0) < 3.0
    assert abs(bench.q[0]) <= 1e-3 and drive.profile.target_rad == 0.0


def test_pp_target_beyond_limit_clamped_with_emcy(bench):
    node = bench.nodes[1]
    bench.enable(1, 1)
    node.sdo[0x6081].raw, node.sdo[0x6083].raw, node.sdo[0x6084].raw = 2_000_000, 5_000_000, 5_000_000
    node.sdo[0x607A].raw = 3_000_000  # 3 rad; 0x607D ends at 1 rad
    node.controlword = 0x1F
    node.controlword = 0x0F
    assert bench.sw() & LIMIT and bench.emcy[1] == [EMCY_REFERENCE_LIMIT]
    assert bench.until(lambda: bench.sw() & TARGET_REACHED, 5.0) < 5.0
    assert abs(bench.q[0] - 1.0) <= 1e-3 and bench.q.max() <= 1.0 + 1e-3


def test_csp_target_beyond_limit_refused_with_emcy(bench):
    """A corrupted CSP target (the sign bit of 0.5 rad flipped) is refused: the axis does not jump
    to the limit, the drive sends EMCY 0x8612 and shows bit 11; sound targets go on."""
    node = bench.nodes[1]
    targets = iter([0.0] * 40 + [-2147483648 * UNIT + 0.5] + [0.0] * 40)

    def cycle():
        node.rpdo[2][0x607A].raw = int(round(next(targets, 0.0) / UNIT))
        node.rpdo[2][0x60B1].raw = 0
        node.rpdo[2].transmit()

    bench.each_cycle = cycle
    bench.enable(1, 8)
    bench.run(0.12)
    drive = bench.station.by_id[1]
    assert bench.emcy[1] == [EMCY_REFERENCE_LIMIT] and drive.sm.state == cia402.OPERATION_ENABLED
    assert abs(bench.q[0]) < 1e-3 and abs(drive.tau_nm) < drive.p.tau_limit_nm
    assert not bench.sw() & LIMIT  # cleared by the next target within the limits


def test_pv_ramp_hold_and_stop(bench):
    node, drive = bench.nodes[1], bench.station.by_id[1]
    bench.enable(1, 3)
    node.sdo[0x6083].raw = node.sdo[0x6084].raw = 1_000_000
    node.sdo[0x60FF].raw = 200_000
    took = bench.until(lambda: bench.sw() & TARGET_REACHED, 2.0)
    assert 0.2 * 0.95 <= took <= 0.2 * 1.25  # 0.2 rad/s at 1 rad/s^2
    samples = []
    bench.run(0.5, each_cycle=lambda: samples.append(bench.qd[0]))
    assert np.abs(np.array(samples) - 0.2).max() <= 0.01
    node.sdo[0x60FF].raw = 0
    assert bench.until(lambda: bench.sw() & TARGET_REACHED, 2.0) < 0.3
    assert abs(bench.qd[0]) < 0.01 and drive.sm.state == cia402.OPERATION_ENABLED and not bench.emcy[1]


def test_pv_stops_at_software_limit(bench):
    node = bench.nodes[1]
    bench.enable(1, 3)
    node.sdo[0x6083].raw = node.sdo[0x6084].raw = 4_000_000
    node.sdo[0x60FF].raw = 2_000_000
    bench.run(1.5)
    assert bench.q.max() <= 1.0 + 2e-3 and abs(bench.qd[0]) < 0.05


@pytest.mark.parametrize("method", [35, 37])
def test_homing_current_position(bench, method):
    node = bench.nodes[1]
    bench.q[0] = 0.3
    bench.run(0.02)
    node.sdo[0x607C].raw = 20_000
    node.sdo[0x6098].raw = method
    bench.enable(1, 6)
    node.controlword = 0x1F
    assert bench.sw() & (ACK | TARGET_REACHED) == ACK | TARGET_REACHED  # attained, reached
    assert abs(node.sdo[0x6064].raw - 20_000) <= 20
    # the limits are relative to the home position now: 0.3 rad + 1 rad
    node.controlword = 0x0F
    node.sdo[0x6060].raw = 1
    node.sdo[0x6081].raw, node.sdo[0x6083].raw, node.sdo[0x6084].raw = 500_000, 2_000_000, 2_000_000
    node.sdo[0x607A].raw = 120_000  # 0.1 rad beyond home (position value = 0.02 at home)
    node.controlword = 0x1F
    node.controlword = 0x0F
    assert bench.until(lambda: bench.sw() & TARGET_REACHED, 2.0) < 2.0
    assert abs(bench.q[0] - 0.4) <= 1e-3


@pytest.mark.parametrize("method, direction", [(34, 1), (33, -1)])
def test_homing_on_index_pulse(bench, method, direction):
    """Methods 33/34 move at 0x6099:2 to the next index pulse (every 0x2040 of joint angle), which
    becomes the home position: attained, reached, and the position value there is the offset."""
    node = bench.nodes[1]
    pitch = node.sdo[0x2040].raw * UNIT
    bench.q[0] = 0.3 * pitch
    node.sdo[0x6098].raw = method
    node.sdo[0x6099][2].raw = 50_000
    node.sdo[0x607C].raw = -5_000
    bench.enable(1, 6)
    node.controlword = 0x1F
    assert not bench.sw() & (ACK | TARGET_REACHED)  # in progress
    assert bench.until(lambda: bench.sw() & TARGET_REACHED, 3.0) < 3.0
    assert bench.sw() & ACK and not bench.sw() & ERROR
    index = pitch if direction > 0 else 0.0
    value = node.sdo[0x6064].raw * UNIT
    assert abs(value - (bench.q[0] - index - 0.005)) <= 2e-6


def test_mode_switch_while_moving_is_bumpless(bench):
    """PV at 0.3 rad/s, then CSP following the position onwards, then PP: the demand starts where
    the last mode left it, no following error, no fault."""
    node, drive = bench.nodes[1], bench.station.by_id[1]
    bench.enable(1, 3)
    node.sdo[0x6083].raw = node.sdo[0x6084].raw = 2_000_000
    node.sdo[0x60FF].raw = 300_000
    bench.run(0.4)
    q = {"pos": drive.profile.pos_rad}

    def cycle():
        q["pos"] += 0.3 * 0.002
        node.rpdo[2][0x607A].raw = int(round(q["pos"] / UNIT))
        node.rpdo[2][0x60B1].raw = 300_000
        node.rpdo[2].transmit()

    node.sdo[0x6060].raw = 8
    errors = []
    bench.run(0.3, each_cycle=lambda: (cycle(), errors.append(abs(drive._k1.pos_rad - bench.q[0]))))
    assert max(errors) < 1e-2 and drive.sm.state == cia402.OPERATION_ENABLED
    assert abs(drive.tau_nm) < drive.p.tau_limit_nm
    node.sdo[0x6060].raw = 1  # PP without a set-point: decelerates at 0x6084 and holds
    bench.run(0.4)
    assert abs(bench.qd[0]) < 0.01 and drive.sm.state == cia402.OPERATION_ENABLED and not bench.emcy[1]


def test_profile_modes_need_no_sync(bench):
    """In PP/PV/HM the SYNC watchdog does not apply (a profile mode needs no SYNC)."""
    bench.enable(1, 3)
    bench.run(0.2, sync=False)
    assert bench.station.by_id[1].sm.state == cia402.OPERATION_ENABLED and not bench.emcy[1]


@pytest.mark.parametrize("index, sub, value, code", [
    (0x6081, 0, 0, ABORT_VALUE_LOW), (0x6081, 0, 20_000_001, ABORT_VALUE_HIGH),
    (0x6083, 0, 0, ABORT_VALUE_LOW), (0x6083, 0, 1_000_000_001, ABORT_VALUE_HIGH),
    (0x6084, 0, 0, ABORT_VALUE_LOW), (0x6085, 0, 0, ABORT_VALUE_LOW),
    (0x607C, 0, 100_000_001, ABORT_VALUE_HIGH), (0x607C, 0, -100_000_001, ABORT_VALUE_LOW),
    (0x607F, 0, 0, ABORT_VALUE_LOW), (0x607F, 0, 20_000_001, ABORT_VALUE_HIGH),
    (0x6099, 1, 0, ABORT_VALUE_LOW), (0x6099, 2, 2_000_001, ABORT_VALUE_HIGH),
    (0x609A, 0, 0, ABORT_VALUE_LOW), (0x60FF, 0, 20_000_001, ABORT_VALUE_HIGH),
    (0x60FF, 0, -20_000_001, ABORT_VALUE_LOW),
    (0x6098, 0, 1, ABORT_VALUE_RANGE), (0x6098, 0, -4, ABORT_VALUE_RANGE), (0x6098, 0, 36, ABORT_VALUE_RANGE),
    (0x6060, 0, 7, ABORT_VALUE_RANGE), (0x6060, 0, 2, ABORT_VALUE_RANGE),
])
def test_sdo_out_of_range_aborted(bench, index, sub, value, code):
    node = bench.nodes[1]
    var = node.sdo[index] if not sub else node.sdo[index][sub]
    before = var.raw
    with pytest.raises(SdoAbortedError) as err:
        var.raw = value
    assert err.value.code == code, hex(err.value.code)
    assert var.raw == before


def test_index_pitch_read_only(bench):
    with pytest.raises(SdoAbortedError) as err:
        bench.nodes[1].sdo[0x2040].raw = 1
    assert err.value.code == 0x06010002
