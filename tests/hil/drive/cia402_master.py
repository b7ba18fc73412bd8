"""An independent CiA 402 master for the drives process: canopen's ``BaseNode402`` and CiA 301/402
standard objects only, the drive's EDS as a vendor's device description, no project code.

Run as ``python tests/hil/drive/cia402_master.py CHANNEL SCENARIO OUT_JSON [options]`` (``--help``;
CHANNEL is the python-can-remote bridge's ``ws://HOST:PORT/``, or with ``--interface socketcan``
a SocketCAN channel such as ``vcan0``); it writes what it saw to OUT_JSON and exits 0 when its
scenario's own checks held, 1 otherwise. The tests (``test_hil_drives_external.py``,
``test_hil_drives_process.py``), ``benchmarks/hil.py --drives-paced`` and
``benchmarks/drives_soak.py`` run it as a process of its own.

Scenarios:
- ``csp``: PDOs by SDO, CSP at ``--cycle-ms``, every drive enabled, joint 1 ``--amplitude-rad`` out
  and back in ``--move-s`` (then held for ``--hold-s``); every drive's actual position (TPDO2 at
  every SYNC) within ``--follow-rad`` of its demand, no EMCY, all still enabled. With
  ``--stop-sync`` SYNC then stops: every drive must quick-stop with EMCY 0x8250.
- ``hm``: homing method ``--method`` with home offset ``--offset-rad`` on ``--node``
  (``BaseNode402.homing``): attained, and 0x6064 then reads the offset.
- ``pp``: a ``--distance-rad`` move at ``--velocity`` and ``--accel``: set-point acknowledged
  (statusword bit 12), target reached (bit 10) and when, the final position.
- ``pv``: ``--velocity`` held (0x606C sampled at every SYNC for ``--hold-s``), then 0x60FF = 0 and
  the stop (bit 10: velocity reached).

A cyclic thread sends SYNC (and in ``csp`` the setpoints) every cycle, paced to the wall clock with
``time.perf_counter``; its SYNC send times are reported (``sync_gap_max_ms``), so that a late
master is told from a drive that faults falsely. Python's collector is frozen after set-up, as a
real-time Python master does, so that a collection cannot hold SYNC back.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import socket
import sys
import threading
import time
from pathlib import Path

import canopen
from canopen.profiles.p402 import BaseNode402

EDS = Path(__file__).resolve().parents[3] / "hil" / "drive402.eds"
NODES = (1, 2, 3, 4, 5, 6)
UNIT = 1e-6  # the EDS's increment: 1e-6 rad, rad/s, rad/s^2
TARGET_REACHED, ACK, FOLLOWING_ERROR = 0x400, 0x1000, 0x2000
HOLDING_TPDO_EVERY = 10


class Cyclic(threading.Thread):
    """SYNC and (CSP) RPDO2 every cycle; records the SYNC send times."""

    def __init__(self, net, nodes, cycle_s: float, csp: bool, interface: str = "remote"):
        super().__init__(daemon=True)
        self.net, self.nodes, self.cycle_s, self.csp = net, nodes, cycle_s, csp
        self.lock = threading.Lock()
        self.target = {n.id: 0 for n in nodes}
        self.velocity = {n.id: 0 for n in nodes}
        self.sent: list[float] = []  # joint 1's target sent right after SYNC k (floats: nothing to collect)
        self.sync_s: list[float] = []
        self.running = True
        self.sync_on = True
        self._cork = Cork(net.bus, interface)

    def run(self) -> None:
        try:  # a real-time thread where permitted (Linux, root or CAP_SYS_NICE), as a PLC's cyclic task
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(15))
        except (AttributeError, OSError):
            pass
        t_next = time.perf_counter()
        while self.running:
            with self.lock, self._cork:
                if self.sync_on:
                    self.net.sync.transmit()
                    self.sync_s.append(time.perf_counter())
                    if self.csp:
                        for node in self.nodes:
                            node.rpdo[2][0x607A].raw = int(self.target[node.id])
                            node.rpdo[2][0x60B1].raw = int(self.velocity[node.id])
                            node.rpdo[2].transmit()
                        self.sent.append(float(self.target[1]))
            t_next += self.cycle_s
            pause = t_next - time.perf_counter()
            if pause < -self.cycle_s:
                t_next = time.perf_counter()  # more than a cycle late: the next SYNC now
            time.sleep(max(pause, 1e-4))  # always yields: a real-time thread must never spin

    def gap_max_ms(self) -> float:
        s = self.sync_s
        return max((b - a for a, b in zip(s, s[1:])), default=0.0) * 1e3

    def gaps(self, beyond_s: float) -> list[tuple[float, float]]:
        """(wall clock s, ms) of each interval between two SYNCs longer than ``beyond_s``."""
        offset = time.time() - time.perf_counter()
        s = self.sync_s
        return [(a + offset, (b - a) * 1e3) for a, b in zip(s, s[1:]) if b - a > beyond_s]


class Cork:
    """TCP_CORK around a cycle's frames on python-can-remote (through python-can's public
    ``fileno``): SYNC and the six setpoints leave as one TCP segment, not seven. No-op on other
    interfaces."""

    def __init__(self, bus, interface: str = "remote"):
        self._sock = None
        if interface == "remote":
            try:
                self._sock = socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_STREAM)
            except (OSError, AttributeError, NotImplementedError):
                self._sock = None

    def __enter__(self):
        if self._sock is not None:
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 1)

    def __exit__(self, *exc):
        if self._sock is not None:
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 0)


def connect(interface: str, channel: str, cycle_s: float, moving: int):
    net = canopen.Network()
    net.connect(interface=interface, channel=channel)
    nodes = [BaseNode402(n, str(EDS)) for n in NODES]
    emcy = {n: [] for n in NODES}
    for node in nodes:
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 2.0
        # an error's EMCY; "error reset" (0x0000, a drive re-enabled after a stop) is none
        node.emcy.add_callback(lambda e, n=node.id: e.code and emcy[n].append(f"0x{e.code:04X}"))
    deadline = time.monotonic() + 30.0
    for node in nodes:  # the drives process may still be starting
        while True:
            try:
                node.sdo[0x1000].raw  # noqa: B018 - an SDO upload: is the drive there?
                break
            except canopen.SdoCommunicationError:
                if time.monotonic() > deadline:
                    raise
    net.nmt.state = "PRE-OPERATIONAL"
    for node in nodes:
        configure(node, cycle_s, 1 if node.id == moving else HOLDING_TPDO_EVERY)
    return net, nodes, emcy


def configure(node: BaseNode402, cycle_s: float, tpdo2_every: int) -> None:
    """Cycle, interpolation period and PDOs by SDO: RPDO1 controlword (event), RPDO2 target
    position and velocity offset (SYNC), TPDO1 statusword and mode display (on change and every
    20 ms: canopen's state changes wait for the next one), TPDO2 actual position and velocity
    (every ``tpdo2_every`` SYNC: each one for the moving axis, fewer for those that hold, so
    that the master's Python keeps its cycle)."""
    node.sdo[0x1006].raw = int(round(cycle_s * 1e6))
    node.sdo[0x60C2][1].raw = int(round(cycle_s * 1e4))
    node.sdo[0x60C2][2].raw = -4
    node.tpdo.read()
    node.rpdo.read()
    for pdo in list(node.rpdo.values()) + list(node.tpdo.values()):
        pdo.clear()
        pdo.enabled = False
    for pdo, indices, trans_type in ((node.rpdo[1], (0x6040,), 255), (node.rpdo[2], (0x607A, 0x60B1), 1),
                                     (node.tpdo[1], (0x6041, 0x6061), 255),
                                     (node.tpdo[2], (0x6064, 0x606C), tpdo2_every)):
        for index in indices:
            pdo.add_variable(index)
        pdo.trans_type = trans_type
        pdo.enabled = True
    node.tpdo[1].event_timer = 20
    node.rpdo.save()
    node.tpdo.save()
    node.setup_402_state_machine(read_pdos=False)


class Watch:
    """Every statusword (TPDO1) and TPDO2 of one node, with their arrival times."""

    def __init__(self, node: BaseNode402):
        self.status: list[tuple[float, int]] = []
        self.feedback: list[tuple[float, int, int]] = []
        node.tpdo[1].add_callback(lambda pdo: self.status.append((time.perf_counter(), pdo[0x6041].raw)))
        node.tpdo[2].add_callback(lambda pdo: self.feedback.append((time.perf_counter(), pdo[0x6064].raw,
                                                                      pdo[0x606C].raw)))

    def first(self, predicate, since: float) -> float | None:
        """When the first statusword after ``since`` for which ``predicate(sw)`` holds came."""
        return next((t for t, sw in list(self.status) if t >= since and predicate(sw)), None)

    def wait(self, predicate, timeout_s: float, since: float = 0.0):
        """The first (time, statusword) after ``since`` for which ``predicate(sw)`` holds, or None."""
        end = time.perf_counter() + timeout_s
        i = 0
        while time.perf_counter() < end:
            while i < len(self.status):
                t, sw = self.status[i]
                i += 1
                if t >= since and predicate(sw):
                    return t, sw
            time.sleep(0.001)
        return None


def enable(nodes) -> None:
    for node in nodes:
        node.state = "OPERATION ENABLED"


def run_csp(args, net, nodes, emcy, cyclic: Cyclic, report: dict) -> bool:
    q0 = {n.id: n.sdo[0x6064].raw for n in nodes}
    with cyclic.lock:
        cyclic.target.update(q0)
    watches = {n.id: Watch(n) for n in nodes}
    cyclic.start()
    time.sleep(0.05)
    with cyclic.lock:
        net.nmt.state = "OPERATIONAL"
        base = len(cyclic.sync_s)  # the first SYNC the drives answer with TPDO2
    time.sleep(0.05)
    report["phases"] = {"operational": time.time()}
    for node in nodes:  # confirmed by TPDO1's 0x6061
        node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    report["phases"]["mode"] = time.time()
    enable(nodes)
    report["phases"]["enabled"] = time.time()
    time.sleep(0.1)
    amp, period_s = args.amplitude_rad / UNIT, args.move_s / args.periods
    t0 = t_start = t_check = time.perf_counter()
    report["recoveries"] = []
    while (t := time.perf_counter() - t_start) < args.move_s + args.hold_s:
        s = min(t, args.move_s) / period_s - (t0 - t_start) / period_s  # out and back: 0.5 (1 - cos 2 pi s)
        with cyclic.lock:
            cyclic.target[1] = q0[1] + amp * 0.5 * (1.0 - math.cos(2 * math.pi * s))
            cyclic.velocity[1] = amp * math.pi / period_s * math.sin(2 * math.pi * s) if t < args.move_s else 0.0
        time.sleep(args.cycle_ms * 1e-3 / 2)
        if args.recover and time.perf_counter() - t_check > 0.1:
            t_check = time.perf_counter()
            if any(n.state != "OPERATION ENABLED" for n in nodes):
                t0 = recover(nodes, cyclic, q0, report)
    k_to = len(cyclic.sync_s) - 1
    deadline = time.monotonic() + 10.0  # every SYNC answered (the drives may be a little behind)
    while time.monotonic() < deadline and len(watches[1].feedback) < k_to - base + 1:
        time.sleep(0.01)
    enabled = [n.state for n in nodes]
    report.update(states_enabled=enabled, emcy_while_running={n: list(e) for n, e in emcy.items()},
                  syncs=k_to + 1, answered={n: len(w.feedback) for n, w in watches.items()})
    reacted = stop_or_disable(args, nodes, emcy, cyclic, watches, report)
    # judged once nothing is time-critical any more. The moving axis: answer i is its actual
    # position at SYNC base + i; the setpoints sent after SYNC k are the demand at SYNC k + 2
    # (latched at k + 1): a cycle either side allowed. The others hold where they were
    err = {}
    for node in nodes:
        got, worst = watches[node.id].feedback, 0.0
        if node.id != 1:
            err[node.id] = max((abs(p - q0[node.id]) for _, p, _ in got), default=0.0) * UNIT
            continue
        for k in range(base + 3, min(k_to, base + len(got) - 1) + 1):
            demand = cyclic.sent[k - 3:k]
            actual = got[k - base][1]
            worst = max(worst, min(demand) - actual, actual - max(demand), 0.0)
        err[node.id] = worst * UNIT
    report["max_error_rad"] = err
    ok = (all(e <= args.follow_rad for e in err.values()) and all(s == "OPERATION ENABLED" for s in enabled)
          and not any(report["emcy_while_running"].values()) and len(watches[1].feedback) >= k_to - base + 1)
    if not args.stop_sync:
        return ok
    return ok and reacted and all(s != "OPERATION ENABLED" for s in report["states_after_stop"])


def recover(nodes, cyclic: Cyclic, q0: dict, report: dict) -> float:
    """``--recover`` (the soak): a drive left OPERATION ENABLED; every target where its axis is,
    every drive enabled again; the motion restarts from there (the time it restarts)."""
    report["recoveries"].append({"t_epoch_s": time.time(), "states": [n.state for n in nodes]})
    with cyclic.lock:
        for node in nodes:
            q0[node.id] = cyclic.target[node.id] = node.tpdo_values.get(0x6064, q0[node.id])
            cyclic.velocity[node.id] = 0
    time.sleep(0.02)
    enable(nodes)
    return time.perf_counter()


def stop_or_disable(args, nodes, emcy, cyclic: Cyclic, watches, report: dict) -> bool:
    """The end of a CSP run: every drive disabled, or (``--stop-sync``) SYNC stopped on purpose:
    every drive must leave OPERATION ENABLED with EMCY 0x8250; whether they all did."""
    if not args.stop_sync:
        for node in nodes:
            node.state = "SWITCH ON DISABLED"
        return True
    with cyclic.lock:
        cyclic.sync_on = False
    t_stop = time.perf_counter()
    end = time.monotonic() + 5.0
    while time.monotonic() < end and not (all(n.state != "OPERATION ENABLED" for n in nodes)
                                          and all("0x8250" in e for e in emcy.values())):
        time.sleep(0.005)
    reacted = [(w.first(lambda sw: (sw & 0x6F) != 0x27, t_stop) or math.nan) - t_stop for w in watches.values()]
    report.update(states_after_stop=[n.state for n in nodes], emcy={n: list(e) for n, e in emcy.items()},
                  reaction_ms=[r * 1e3 for r in reacted])
    return all("0x8250" in e for e in emcy.values()) and all(math.isfinite(r) for r in reacted)


def start_sync(net, cyclic: Cyclic) -> None:
    cyclic.start()
    time.sleep(0.05)
    net.nmt.state = "OPERATIONAL"
    time.sleep(0.05)


def run_hm(args, net, nodes, emcy, cyclic: Cyclic, report: dict) -> bool:
    node = nodes[args.node - 1]
    start_sync(net, cyclic)
    node.sdo[0x607C].raw = int(round(args.offset_rad / UNIT))
    node.sdo[0x6098].raw = args.method
    before = node.sdo[0x6064].raw
    homed = node.homing(timeout=10.0)
    sw = node.sdo[0x6041].raw
    position = node.sdo[0x6064].raw
    node.state = "SWITCH ON DISABLED"
    report.update(homed=homed, statusword=f"0x{sw:04X}", position_before=before, position_after=position,
                  home_offset=node.sdo[0x607C].raw, emcy={n: e for n, e in emcy.items()})
    return homed and bool(sw & ACK) and not any(emcy.values())


def start_profile(args, net, nodes, cyclic: Cyclic, mode: str):
    """SYNC running, ``--node`` in the profile mode ``mode`` with the profile's velocity and
    accelerations, enabled: (node, its Watch)."""
    node = nodes[args.node - 1]
    start_sync(net, cyclic)
    watch = Watch(node)
    node.op_mode = mode
    node.sdo[0x6081].raw = int(round(args.velocity / UNIT))
    node.sdo[0x6083].raw = int(round(args.accel / UNIT))
    node.sdo[0x6084].raw = int(round(args.accel / UNIT))
    enable([node])
    return node, watch


def run_pp(args, net, nodes, emcy, cyclic: Cyclic, report: dict) -> bool:
    node, watch = start_profile(args, net, nodes, cyclic, "PROFILED POSITION")
    start = node.sdo[0x6064].raw
    target = start + int(round(args.distance_rad / UNIT))
    node.sdo[0x607A].raw = target
    t_cmd = time.perf_counter()
    node.controlword = 0x1F  # enable operation + new set-point (absolute, not immediately)
    ack = watch.wait(lambda sw: sw & ACK, 2.0, t_cmd)
    node.controlword = 0x0F  # the handshake: bit 4 back to 0, the drive drops bit 12
    reached = watch.wait(lambda sw: sw & TARGET_REACHED and not sw & ACK, 5.0, ack[0] if ack else t_cmd)
    time.sleep(0.2)
    final = node.sdo[0x6064].raw
    d, v, a = abs(args.distance_rad), args.velocity, args.accel
    t_profile = 2 * math.sqrt(d / a) if d < v * v / a else d / v + v / a  # triangle or trapezoid
    node.state = "SWITCH ON DISABLED"
    report.update(acknowledged=ack is not None, reached=reached is not None,
                  t_reached_s=(reached[0] - t_cmd) if reached else None, t_profile_s=t_profile,
                  target=target, final=final, final_error_rad=(final - target) * UNIT,
                  emcy={n: e for n, e in emcy.items()})
    return (ack is not None and reached is not None and reached[0] - t_cmd <= 1.25 * t_profile
            and abs(final - target) * UNIT <= 1e-3 and not any(emcy.values()))


def run_pv(args, net, nodes, emcy, cyclic: Cyclic, report: dict) -> bool:
    node, watch = start_profile(args, net, nodes, cyclic, "PROFILED VELOCITY")
    node.sdo[0x60FF].raw = int(round(args.velocity / UNIT))
    t_cmd = time.perf_counter()  # the SDO answer came after the drive took it: later statuswords are the new target's
    reached = watch.wait(lambda sw: sw & TARGET_REACHED, 3.0, t_cmd)
    t_hold = time.perf_counter()
    time.sleep(args.hold_s)
    held = [v * UNIT for t, _, v in watch.feedback if t >= t_hold]
    node.sdo[0x60FF].raw = 0
    t_zero = time.perf_counter()
    stopped = watch.wait(lambda sw: sw & TARGET_REACHED, 3.0, t_zero)
    time.sleep(0.1)
    v_end = node.sdo[0x606C].raw * UNIT
    node.state = "SWITCH ON DISABLED"
    dev = max((abs(v - args.velocity) for v in held), default=math.inf)
    report.update(reached=reached is not None, samples=len(held), mean_rad_s=sum(held) / max(len(held), 1),
                  max_deviation_rad_s=dev, stopped=stopped is not None,
                  t_stop_s=(stopped[0] - t_zero) if stopped else None, velocity_after_stop_rad_s=v_end,
                  emcy={n: e for n, e in emcy.items()})
    return (reached is not None and len(held) > 10 and dev <= 0.05 * abs(args.velocity) and stopped is not None
            and abs(v_end) <= 0.05 * abs(args.velocity) and not any(emcy.values()))


SCENARIOS = {"csp": run_csp, "hm": run_hm, "pp": run_pp, "pv": run_pv}


def parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("channel", help="the bus: the bridge's ws://HOST:PORT/ (remote), or e.g. vcan0 (socketcan)")
    p.add_argument("scenario", choices=sorted(SCENARIOS))
    p.add_argument("out_json", type=Path)
    p.add_argument("--interface", default="remote", help="python-can interface (default remote)")
    p.add_argument("--cycle-ms", type=float, default=2.0)
    p.add_argument("--move-s", type=float, default=2.0)
    p.add_argument("--hold-s", type=float, default=0.3)
    p.add_argument("--amplitude-rad", type=float, default=0.1)
    p.add_argument("--periods", type=int, default=1, help="csp: the out-and-back motion this many times in --move-s")
    p.add_argument("--follow-rad", type=float, default=5e-3)
    p.add_argument("--stop-sync", action="store_true")
    p.add_argument("--recover", action="store_true", help="csp: re-enable drives that stopped, and go on (the soak)")
    p.add_argument("--node", type=int, default=1)
    p.add_argument("--method", type=int, default=37)
    p.add_argument("--offset-rad", type=float, default=0.02)
    p.add_argument("--distance-rad", type=float, default=0.1)
    p.add_argument("--velocity", type=float, default=0.5)
    p.add_argument("--accel", type=float, default=2.0)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    sys.setswitchinterval(5e-4)  # the cyclic thread must not wait 5 ms for the GIL
    report = {"scenario": args.scenario, "ok": False}
    net, nodes, emcy = connect(args.interface, args.channel, args.cycle_ms * 1e-3,
                               1 if args.scenario == "csp" else args.node)
    cyclic = Cyclic(net, nodes, args.cycle_ms * 1e-3, csp=args.scenario == "csp", interface=args.interface)
    gc.collect()
    gc.freeze()  # set-up's objects never scanned again,
    gc.disable()  # and no collection at all while the cycle runs (a gen-2 pass held SYNC 18 ms)
    try:
        report["ok"] = SCENARIOS[args.scenario](args, net, nodes, emcy, cyclic, report)
    finally:
        cyclic.running = False
        if cyclic.is_alive():
            cyclic.join(2.0)
        report["sync_gap_max_ms"] = cyclic.gap_max_ms()
        report["sync_gaps"] = cyclic.gaps(3 * args.cycle_ms * 1e-3)  # beyond the drives' default watchdog
        report["syncs_sent"] = len(cyclic.sync_s)
        args.out_json.write_text(json.dumps(report))
        net.nmt.state = "PRE-OPERATIONAL"
        net.disconnect()
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
