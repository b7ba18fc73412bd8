"""Acceptance (issue 15): the drive emulators driven by canopen's ``BaseNode402`` alone, as an
independent master would: two ``canopen.Network``s on python-can's virtual bus with canopen's own
notifier threads, wall-clock timing, no ``hil.master`` and no ``hil.bus``. NMT, SDO, PDO mapping
by canopen's PdoMap API, CSP motion, SYNC loss, and ``op_mode`` read through a TPDO."""
import threading
import time
import uuid

import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402

from hil import cia402
from hil.drive import DriveEmulator, IsolatingNotify
from hil.units import EMCY_RPDO_TIMEOUT, object_dictionaries
from waiter_env.control import CascadedPDGains

IDS = (1, 2)
DT = 4e-4
CYCLE_S = 0.01  # soft real time on a shared machine: a 10 ms cycle, 10 cycles of SYNC loss allowed
INERTIA = 0.5


class DriveSideNetwork(IsolatingNotify, canopen.Network):
    """The drives' network: frames from canopen's notifier thread, the drives' loops from ours."""

    def __init__(self, lock):
        super().__init__()
        self.lock = lock

    def notify(self, can_id, data, timestamp):
        with self.lock:
            super().notify(can_id, data, timestamp)


class Station:
    """Two drives stepped in wall-clock time (at most 20 ms of loop time per wake-up) on a rigid
    inertia per axis."""

    def __init__(self, channel: str):
        self.lock = threading.RLock()
        self.net = DriveSideNetwork(self.lock)
        self.net.connect(interface="virtual", channel=channel)
        ods = object_dictionaries(IDS)
        with self.lock:
            self.drives = [DriveEmulator(n, self.net, DT, 0.0, time.monotonic, ods[n]) for n in IDS]
        self.q, self.qd = np.zeros(len(IDS)), np.zeros(len(IDS))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        with self.lock:
            for d in self.drives:
                d.boot()
        self._thread.start()

    def _run(self):
        t0, done = time.monotonic(), 0
        while not self._stop.is_set():
            due = min(int((time.monotonic() - t0) / DT) - done, 50)
            with self.lock:
                for _ in range(due):
                    for j, d in enumerate(self.drives):
                        tau = d.step(self.q[j], self.qd[j])
                        self.qd[j] += tau / INERTIA * DT
                        self.q[j] += self.qd[j] * DT
            done += max(due, 0)
            time.sleep(0.001)

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.net.disconnect()


class Cyclic(threading.Thread):
    """The master application's cyclic task: RPDO2/RPDO3 setpoints, then SYNC, every CYCLE_S."""

    def __init__(self, net, nodes):
        super().__init__(daemon=True)
        self.net, self.nodes = net, nodes
        self.targets = {n.id: 0.0 for n in nodes}
        self.sync_on = True
        self._halt = threading.Event()

    def run(self):
        t = time.monotonic()
        while not self._halt.is_set():
            for node in self.nodes:
                node.rpdo[2][0x607A].raw = int(round(self.targets[node.id] * 1e6))
                node.rpdo[2][0x60B1].raw = 0
                node.rpdo[2].transmit()
                node.rpdo[3].transmit()
            if self.sync_on:
                self.net.sync.transmit()
            t += CYCLE_S
            time.sleep(max(0.0, t - time.monotonic()))

    def stop(self):
        self._halt.set()
        self.join(2.0)


def wait_until(predicate, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@pytest.fixture
def bus():
    channel = f"bn402-{uuid.uuid4().hex}"
    station = Station(channel)
    master = canopen.Network()
    master.connect(interface="virtual", channel=channel)
    ods = object_dictionaries(IDS)
    nodes = [master.add_node(BaseNode402(n, ods[n])) for n in IDS]
    station.start()
    yield station, master, nodes
    master.disconnect()
    station.close()


def configure(node: BaseNode402) -> None:
    """SDO parameters and the PDO layout with canopen's PdoMap API (PRE-OPERATIONAL)."""
    gains = CascadedPDGains.from_inertia([INERTIA], bandwidth_rad_s=60.0)
    node.sdo[0x2010].raw = float(gains.kp_pos_1_s[0])
    node.sdo[0x2011].raw = float(gains.kv_nm_s_rad[0])
    node.sdo[0x2014].raw = INERTIA
    node.sdo[0x60C2][1].raw = int(CYCLE_S * 1e3)
    node.sdo[0x60C2][2].raw = -3
    node.sdo[0x2020].raw = 10
    # 0x1006 = 0: no SYNC period check (sleep jitter on a loaded machine could trip it)
    node.sdo[0x1006].raw = 0
    node.tpdo.read()
    node.rpdo.read()
    layout = ((node.tpdo[1], (0x6041, 0x6061), 255, 20), (node.tpdo[2], (0x6064,), 1, None),
              (node.rpdo[1], (0x6040,), 255, None), (node.rpdo[2], (0x607A, 0x60B1), 1, None),
              (node.rpdo[3], (0x60B2,), 1, None))
    for pdo, objects, trans_type, event_timer in layout:
        pdo.clear()
        for index in objects:
            pdo.add_variable(index)
        pdo.trans_type = trans_type
        pdo.event_timer = event_timer
        pdo.enabled = True
        pdo.save()
    node.tpdo[3].enabled = False
    node.tpdo[3].save()
    node.setup_402_state_machine(read_pdos=True)


def test_base_node_402_alone_runs_the_drives(bus):
    station, net, nodes = bus
    assert wait_until(lambda: all(n.nmt.state == "PRE-OPERATIONAL" for n in nodes))  # boot-up heard
    for node in nodes:
        assert node.sdo[0x1000].raw == 0x00020192 and node.sdo[0x6502].raw == 0x3A5
        configure(node)
    cyclic = Cyclic(net, nodes)
    net.nmt.state = "OPERATIONAL"
    cyclic.start()
    try:
        assert wait_until(lambda: all(d.node.nmt.state == "OPERATIONAL" for d in station.drives))
        # op_mode through TPDO1 (0x6061, event timer 20 ms): set by SDO, confirmed by the TPDO
        node = nodes[1]
        node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
        assert node.op_mode == "CYCLIC SYNCHRONOUS VELOCITY"
        node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
        assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION" and 0x6061 in node.tpdo_pointers
        for node in nodes:
            node.state = "OPERATION ENABLED"
        assert all(d.sm.state == "OPERATION ENABLED" for d in station.drives)
        # CSP: 0.05 rad in 0.5 s, then hold; actual position back through TPDO2 (SYNC)
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < 0.5:
            cyclic.targets = {1: 0.1 * t, 2: -0.1 * t}
            time.sleep(CYCLE_S / 2)
        sw_moving = [n.statusword for n in nodes]
        cyclic.targets = {1: 0.05, 2: -0.05}
        assert wait_until(lambda: all(abs(abs(n.tpdo_values[0x6064]) - 50000) < 1000 for n in nodes), 1.5)
        assert wait_until(lambda: all(n.statusword & cia402.TARGET_REACHED for n in nodes), 1.0)
        assert all(sw & cia402.DRIVE_FOLLOWS for sw in sw_moving)
        assert all(n.state == "OPERATION ENABLED" and not n.emcy.log for n in nodes)
        # SYNC loss: the drives quick-stop with EMCY 0x8250 and end in SWITCH ON DISABLED
        cyclic.sync_on = False
        assert wait_until(lambda: all([e.code for e in n.emcy.log] == [EMCY_RPDO_TIMEOUT] for n in nodes))
        assert wait_until(lambda: all(n.state == "SWITCH ON DISABLED" for n in nodes), 2.0)
        assert nodes[0].sdo[0x603F].raw == EMCY_RPDO_TIMEOUT
        # SYNC back, re-enabled: the error is cleared with EMCY 0x0000
        cyclic.targets = {n.id: float(station.q[j]) for j, n in enumerate(nodes)}
        cyclic.sync_on = True
        for node in nodes:
            node.state = "OPERATION ENABLED"
            assert node.sdo[0x603F].raw == 0 and node.sdo[0x1001].raw == 0
            assert wait_until(lambda n=node: n.emcy.log[-1].code == 0) and node.emcy.active == []
        for node in nodes:
            node.state = "SWITCH ON DISABLED"
        assert all(d.sm.state == "SWITCH ON DISABLED" for d in station.drives)
    finally:
        cyclic.stop()
    net.nmt.state = "STOPPED"
    assert wait_until(lambda: all(d.node.nmt.state == "STOPPED" for d in station.drives))
