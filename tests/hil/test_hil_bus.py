"""Bus layer: the bus-load model against a hand calculation, CAN logs, SocketCAN, bad frames."""
import socket

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.bus import BusConfig, Link
from hil.busload import (BusLoadError, BusLoadWarning, BusTiming, bus_load, check_bus_load,
                         classic_frame_bits)
from hil.master import cyclic_frame_bytes


def test_bus_load_refuses_400us_and_accepts_2ms_on_classic_can():
    """Hand calculation, classic CAN at 1 Mbit/s, 11-bit ids, worst-case stuffing 55 + 10 n bits:
    SYNC (0 bytes) 55; per axis RPDO2 (8 bytes) 135 + RPDO3 (2) 75 + TPDO2 (4) 95 = 305 bits;
    55 + 6 * 305 = 1885 bits = 1885 us. At 400 us that is 471 % (refused); at 2 ms, 94.25 %
    (accepted, with the > 70 % warning). Without stuffing: 47 + 6 * (111 + 63 + 79) = 1565 us."""
    frames = cyclic_frame_bytes(6)
    assert sorted(frames) == sorted([0] + [8, 2, 4] * 6)
    assert [classic_frame_bits(n) for n in (0, 2, 4, 8)] == [55, 75, 95, 135]
    with pytest.raises(BusLoadError, match=r"1885 us of wire time per 400 us cycle: bus load 471%"):
        check_bus_load(bus_load(frames, 400e-6))
    with pytest.warns(BusLoadWarning, match="bus load 94%"):
        load = check_bus_load(bus_load(frames, 2e-3))
    assert load.busy_worst_s == pytest.approx(1885e-6)
    assert load.busy_nominal_s == pytest.approx(1565e-6)
    assert load.load_worst == pytest.approx(0.9425)


def test_can_fd_fits_where_classic_does_not():
    """1 ms cycle: classic CAN needs 1885 us (refused). CAN FD at 1/5 Mbit/s: every frame has 33
    nominal bits (arbitration 17 + 4 stuff, tail 12) = 33 us, plus data-phase bits at 5 Mbit/s:
    1 + 4 + 8n, worst-case stuffing, stuff count 4, CRC-17, 6 fixed stuff bits, delimiter 1:
    0 bytes 34 bits (6.8 us), 2 bytes 54 (10.8 us), 4 bytes 74 (14.8 us), 8 bytes 114 (22.8 us).
    19 * 33 + 6.8 + 6 * (22.8 + 10.8 + 14.8) = 924.2 us: fits (92 %)."""
    frames = cyclic_frame_bytes(6)
    with pytest.raises(BusLoadError):
        check_bus_load(bus_load(frames, 1e-3))
    fd = bus_load(frames, 1e-3, BusTiming(fd=True))
    assert fd.busy_worst_s == pytest.approx(924.2e-6)
    with pytest.warns(BusLoadWarning):
        check_bus_load(fd)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_logs_read_back_with_python_can(tmp_path, suffix):
    link = Link(BusConfig(epoch_s=0.0), clock=lambda: 1.25)
    got = []
    link.attach("drives", got.append)
    net = link.network("master")
    frames = [(0x080, b""), (0x301, bytes(range(8))), (0x401, b"\x10\x27"),
              (0x601, b"\x40\x00\x10\x00\x00\x00\x00\x00")]
    for cid, data in frames:
        net.send_message(cid, data)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames  # dispatched synchronously
    path = link.write_log(tmp_path / f"hil{suffix}")
    back = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == frames
    # each frame has its own time on the wire (1 Mbit/s, nominal bits): SYNC 47 us, 8 bytes 111 us, ...
    gaps = [b.timestamp - a.timestamp for a, b in zip(back, back[1:])]
    assert gaps == pytest.approx([111e-6, 63e-6, 111e-6], abs=1.5e-6)
    link.close()


def _has_af_can():
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True, ""
    except (OSError, AttributeError) as exc:
        return False, f"the kernel has no AF_CAN support ({exc})"


@pytest.mark.skipif(not _has_af_can()[0], reason=_has_af_can()[1] or "AF_CAN available")
def test_socketcan_vcan0_round_trip():
    config = BusConfig(interface="socketcan", channel="vcan0", recv_timeout_s=0.01)
    link = Link(config, clock=lambda: 0.0)
    got = []
    link.attach("drives", got.append)
    link.network("master").send_message(0x080, b"")
    assert [m.arbitration_id for m in got] == [0x080]
    link.close()


frame_ids = st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x000, 0x080, 0x201, 0x302, 0x403, 0x604, 0x185]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(st.tuples(frame_ids, st.binary(max_size=8)), min_size=1, max_size=25))
def test_random_frames_never_crash_a_drive(scenario, station, frames):
    """Random ids and payloads: each is dispatched, ignored or counted; the drives keep working."""
    rig = station
    before = [d.counters.malformed + d.counters.unknown_cob_id for d in rig.station.drives]
    for cid, data in frames:
        rig.link.inject(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
    after = [d.counters.malformed + d.counters.unknown_cob_id for d in rig.station.drives]
    assert all(a >= b for a, b in zip(after, before))
    tau = rig.station.step(rig.plant.q, rig.plant.qd)
    assert np.all(np.isfinite(tau))
    # the SDO server still answers (reset NMT so that the node listens)
    rig.link.inject(can.Message(arbitration_id=0x000, data=b"\x80\x00", is_extended_id=False))
    assert rig.master.nodes[0].sdo[0x1000].raw == 0x00020192


@pytest.fixture(scope="module")
def station(scenario):
    from rigs import make_rig
    from waiter_env.plant.simulation import default_start
    rig = make_rig(scenario, default_start(scenario))
    rig.power_up()
    rig.master.configure(rig.gains)
    yield rig
    rig.close()


def test_wrong_length_and_unknown_ids_are_counted_and_ignored(station):
    rig = station
    node = rig.master.nodes[1]
    m0, u0 = node.sdo[0x2030].raw, node.sdo[0x2031].raw
    rig.link.inject(can.Message(arbitration_id=0x302, data=b"\x01\x02\x03", is_extended_id=False))  # RPDO2: 8 bytes
    rig.link.inject(can.Message(arbitration_id=0x602, data=b"\x40\x00", is_extended_id=False))  # SDO: 8 bytes
    rig.link.inject(can.Message(arbitration_id=0x123, data=b"\xff", is_extended_id=False))  # nobody's
    assert node.sdo[0x2030].raw == m0 + 2
    assert node.sdo[0x2031].raw == u0 + 1
    assert rig.station.by_id[2].sm.state == "SWITCH ON DISABLED"
