"""The master on the controller side: canopen's own client stack drives the emulated drives.

``canopen.Network`` (a ``SyncNetwork``: frames dispatched by the ``Link``), one
``canopen.profiles.p402.BaseNode402`` per axis for NMT, SDO configuration and the CiA 402
state machine, the network's ``SyncProducer`` for SYNC, cyclic RPDOs with the plan's setpoints
and TPDO feedback. The PDO layout (written by SDO, ``configure``):

=======  ============  =====  ===============================================  ======
PDO      COB-ID        type   objects                                          bytes
=======  ============  =====  ===============================================  ======
RPDO1    0x200 + id    255    controlword 0x6040 (event: used by BaseNode402)  2
RPDO2    0x300 + id    1      target position 0x607A, velocity offset 0x60B1   8
RPDO3    0x400 + id    1      torque offset 0x60B2                             2
TPDO1    0x180 + id    255    statusword 0x6041 (sent when it changes)         2
TPDO2    0x280 + id    1      position actual 0x6064                           4
=======  ============  =====  ===============================================  ======

Per cycle that is SYNC plus 18 frames; ``cyclic_frame_bytes`` feeds the bus-load model.

**Watching the drives.** Once every drive is enabled the master is armed: at each SYNC it looks
at what came from every drive since the last one and quick-stops every axis (controlword 0x02
by RPDO1, at once) on the first of

- a statusword (TPDO1) that is not OPERATION ENABLED (a drive's own quick stop, FAULT REACTION
  ACTIVE, FAULT, a disabled drive);
- an error EMCY (any code but 0x0000, "error reset or no error");
- a heartbeat that is late by 2.5 periods (the consumer's timeout, as 0x1016 would; recorded as
  CiA 301's 0x8130 "heartbeat error"), or one that reports an NMT state other than OPERATIONAL;
- no position feedback (TPDO2) for ``loss_limit_cycles`` SYNCs, or more than one per SYNC (a
  SYNC it did not send);
- its own controller going bus-off (then the drives stop themselves: their SYNC watchdog).

On a real bus (the link's ``receive_thread``: frames come whenever the peers send them) the
feedback count is judged over the whole run instead of per cycle: an answer that comes after the
next SYNC (the peer or its transport was descheduled) is jitter, not a SYNC the master did not
send; more answers than SYNCs since arming (one may be in flight then) is. An interface that
fails to receive is a cause as well.

A drive's reaction inside a cycle is therefore answered at the next SYNC, at most one bus cycle
later; one at the SYNC (a missing setpoint) in the same cycle. ``stop`` names the cause (which
drive, what it reported, when); ``error`` is its one line, and the run is failed.

**Enabling** walks each drive with canopen's CiA 402 transition table (``State402``), one
controlword per transition, each confirmed by the statusword TPDO. Lock-step has no time to
wait in, so an unconfirmed transition is checked once by an SDO read of 0x6041 and is a
``MasterError`` naming the drive, the TPDO and both readings: never a poll loop (canopen's
``BaseNode402.state`` setter reads 0x6041 by SDO in a loop until its wall-clock timeout when the
TPDO does not come).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import canopen
import numpy as np
from canopen.profiles.p402 import BaseNode402, State402

from waiter_env.control import CascadedPDGains
from waiter_env.errors import WaiterError

from . import cia402
from .drive.dictionary import pdo_codec
from .units import (ACCEL_UNIT_RAD_S2, EDS_PATH, EMCY_BUS_OFF_RECOVERED, EMCY_HEARTBEAT, POSITION_UNIT_RAD,
                    RATED_TORQUE_FRACTION, VELOCITY_UNIT_RAD_S, to_increments, INT16_MIN, INT16_MAX)

RPDO_LAYOUT = {1: ((0x6040,), 255), 2: ((0x607A, 0x60B1), 1), 3: ((0x60B2,), 1)}
TPDO_LAYOUT = {1: ((0x6041,), 255), 2: ((0x6064,), 1)}
OBJECT_BYTES = {0x6040: 2, 0x6041: 2, 0x607A: 4, 0x60B1: 4, 0x60B2: 2, 0x6064: 4}
QUICK_STOP_CW = 0x02
NMT_OPERATIONAL = 0x05
HEARTBEAT_TIMEOUT_PERIODS = 2.5
CONFIRM_TIMEOUT_S = 0.4  # a real bus: how long a transition may take to be confirmed by TPDO1


class MasterError(WaiterError, RuntimeError):
    """The master could not configure or enable a drive."""


def cyclic_frame_bytes(n_axes: int) -> list[int]:
    """Data lengths of the frames of one bus cycle: SYNC and each axis's synchronous PDOs."""
    per_axis = [sum(OBJECT_BYTES[o] for o in objs) for layout in (RPDO_LAYOUT, TPDO_LAYOUT)
                for objs, tt in layout.values() if tt <= 240]
    return [0] + per_axis * n_axes


def interpolation_period(cycle_s: float) -> tuple[int, int]:
    """0x60C2 (interpolation time period): the cycle as mantissa (UNSIGNED8) x 10^exponent s, the
    largest exponent that is exact (4 ms: 4 x 10^-3; 2.8 ms: 28 x 10^-4)."""
    for exponent in (-3, -4, -5, -6):
        mantissa = cycle_s / 10.0**exponent
        if abs(mantissa - round(mantissa)) < 1e-6 and round(mantissa) <= 255:
            return int(round(mantissa)), exponent
    raise MasterError(f"bus cycle {cycle_s} s cannot be written to 0x60C2 (mantissa 0-255 x 10^-3..-6 s)")


@dataclass(frozen=True)
class DriveSettings:
    """What the master writes to every drive by SDO before enabling it (SI units; per axis arrays
    come from the scenario and the gains).

    Attributes:
        following_error_window_rad / following_error_timeout_ms: 0x6065 / 0x6066.
        quick_stop_option: 0x605A (2: ramp at 0x6085, then SWITCH ON DISABLED).
        fault_reaction: 0x605E (2: quick-stop ramp, then FAULT).
        quick_stop_decel_rad_s2 / profile_decel_rad_s2: 0x6085 / 0x6084.
        loss_limit_cycles / loss_reaction: 0x2020 / 0x2021 (0 quick stop, 1 fault); the master's
            feedback watchdog uses the same count.
        heartbeat_ms: 0x1017 (0: off).
    """

    following_error_window_rad: float = 0.05
    following_error_timeout_ms: int = 10
    quick_stop_option: int = 2
    fault_reaction: int = 2
    quick_stop_decel_rad_s2: float = 20.0
    profile_decel_rad_s2: float = 5.0
    loss_limit_cycles: int = 3
    loss_reaction: int = 0
    heartbeat_ms: int = 100
    mode: int = cia402.MODE_CSP


class Master:
    """The CANopen master of the six axes.

    Args:
        link: the bus link (``hil.bus.Link``).
        node_ids: the drives' node ids, in joint order.
        tau_max_nm, q_min_rad, q_max_rad: (n,) limits written to the drives (0x6076/0x6072, 0x607D).
        cycle_s: the bus cycle, s (0x1006, 0x60C2).
        ods: parsed EDS per node id (``units.object_dictionaries``); default: parse the EDS.
    """

    def __init__(self, link, node_ids, tau_max_nm, q_min_rad, q_max_rad, cycle_s: float, ods=None):
        # BaseNode402 warns that 0x6060/0x6061 are not in a PDO: the mode is set once, by SDO, on
        # purpose (its PDO path waits for a TPDO with a wall-clock timeout, which lock-step lacks)
        logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
        self.link = link
        self.network = link.network("master")
        ods = ods or {}
        self.nodes = [BaseNode402(n, ods.get(n, str(EDS_PATH))) for n in node_ids]
        for node in self.nodes:
            self.network.add_node(node)
        self.tau_max_nm = np.asarray(tau_max_nm, float)
        self.rated_nm = self.tau_max_nm * RATED_TORQUE_FRACTION
        self.q_min_rad, self.q_max_rad = np.asarray(q_min_rad, float), np.asarray(q_max_rad, float)
        self.cycle_s = float(cycle_s)
        n = len(self.nodes)
        self.position_actual_rad = np.full(n, np.nan)
        self.feedback_count = np.zeros(n, int)
        self.emcy: list[dict] = []
        self.events: list[dict] = []
        self.heartbeats = np.zeros(n, int)
        self.last_heartbeat_s = np.full(n, np.nan)
        self.heartbeat_period_s = 0.0
        self.loss_limit_cycles = 3
        self.sync_count = 0
        self.armed = False
        self.stopping = False
        self.stop: dict | None = None
        self._pending: list[dict] = []
        self._quick_stop_unsent = False
        self._bus_offs_seen = 0
        self._feedback_in_cycle = np.zeros(n, int)
        self._feedback_missing = np.zeros(n, int)
        self._setpoint_vars: list[tuple] = []
        self._feedback_codec: list[tuple] = []
        self._armed_feedback = np.zeros(n, int)
        self._armed_syncs = 0
        # called while a transition waits for its confirmation on a real bus: the runner keeps
        # the bus cycle (SYNC, setpoints) going, so the drives enabled first keep their SYNC
        self.idle = None
        self.confirm_timeout_s = CONFIRM_TIMEOUT_S

    @property
    def error(self) -> str | None:
        """The run's failure in one line (the cause of the master's stop), or None."""
        if self.stop is None:
            return None
        return (f"{self.stop['what']} at {self.stop['t_s']:.4f} s: the master quick-stopped every axis at "
                f"{self.stop['t_stop_s']:.4f} s")

    # --- configuration ------------------------------------------------------------------------
    def configure(self, gains: CascadedPDGains, settings: DriveSettings = DriveSettings()) -> None:
        """NMT pre-operational, limits, gains, modes and the PDO layout by SDO, then OPERATIONAL."""
        self.network.nmt.state = "PRE-OPERATIONAL"
        self.heartbeat_period_s = settings.heartbeat_ms * 1e-3
        self.loss_limit_cycles = max(1, int(settings.loss_limit_cycles))
        self.last_heartbeat_s[:] = self.link.clock()
        for j, node in enumerate(self.nodes):
            try:
                self._write_parameters(j, node, gains, settings)
                self._write_pdo_layout(node)
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
                raise MasterError(f"drive {node.id}: configuration by SDO failed: {exc}") from None
            node.setup_402_state_machine(read_pdos=False)
            node.emcy.add_callback(lambda e, j=j: self._on_emcy(j, e))
            node.nmt.add_heartbeat_callback(lambda state, j=j: self._on_heartbeat(j, state))
            # the feedback TPDO is decoded here (a struct per cycle); BaseNode402 only needs TPDO1
            node.tpdo[2].callbacks = [lambda pdo, j=j: self._on_feedback(j, pdo)]
            rp2, rp3 = node.rpdo[2], node.rpdo[3]
            (_, pos, o_pos), (_, vel, o_vel) = pdo_codec(rp2)
            (_, tau, o_tau), = pdo_codec(rp3)
            self._setpoint_vars.append((rp2, rp3, pos.pack_into, o_pos, vel.pack_into, o_vel, tau.pack_into, o_tau))
            self._feedback_codec.append(pdo_codec(node.tpdo[2])[0])
        self.network.nmt.state = "OPERATIONAL"

    def _write_parameters(self, j: int, node: BaseNode402, gains: CascadedPDGains, s: DriveSettings) -> None:
        sdo = node.sdo
        sdo[0x1006].raw = int(round(self.cycle_s * 1e6))
        mantissa, exponent = interpolation_period(self.cycle_s)
        sdo[0x60C2][1].raw = mantissa
        sdo[0x60C2][2].raw = exponent
        sdo[0x6076].raw = int(round(self.rated_nm[j] * 1e3))
        sdo[0x6072].raw = int(round(1000.0 / RATED_TORQUE_FRACTION))
        sdo[0x607D][1].raw = to_increments(self.q_min_rad[j], POSITION_UNIT_RAD)
        sdo[0x607D][2].raw = to_increments(self.q_max_rad[j], POSITION_UNIT_RAD)
        sdo[0x6065].raw = to_increments(s.following_error_window_rad, POSITION_UNIT_RAD, 0)
        sdo[0x6066].raw = int(s.following_error_timeout_ms)
        sdo[0x605A].raw = s.quick_stop_option
        sdo[0x605E].raw = s.fault_reaction
        sdo[0x6085].raw = to_increments(s.quick_stop_decel_rad_s2, ACCEL_UNIT_RAD_S2, 0, 2**32 - 1)
        sdo[0x6084].raw = to_increments(s.profile_decel_rad_s2, ACCEL_UNIT_RAD_S2, 0, 2**32 - 1)
        sdo[0x2020].raw = s.loss_limit_cycles
        sdo[0x2021].raw = s.loss_reaction
        inertia = gains.inertia_kg_m2[j] if gains.inertia_kg_m2 is not None else 0.0
        limit = gains.integral_limit_nm[j]
        for index, value in ((0x2010, gains.kp_pos_1_s[j]), (0x2011, gains.kv_nm_s_rad[j]),
                             (0x2012, gains.ki_vel_nm_rad[j]), (0x2013, limit if np.isfinite(limit) else 0.0),
                             (0x2014, inertia)):
            sdo[index].raw = float(value)
        sdo[0x6060].raw = s.mode
        sdo[0x1017].raw = s.heartbeat_ms

    def _write_pdo_layout(self, node: BaseNode402) -> None:
        for maps, layout in ((node.rpdo, RPDO_LAYOUT), (node.tpdo, TPDO_LAYOUT)):
            for number, pdo in maps.map.items():
                pdo.read(from_od=True)  # COB-IDs from the EDS
                pdo.clear()
                pdo.enabled = number in layout
                if pdo.enabled:
                    objs, pdo.trans_type = layout[number]
                    for index in objs:
                        pdo.add_variable(index)
                pdo.save()

    # --- the state machine (canopen's CiA 402 transition table) -------------------------------
    def enable(self, real_bus: bool = False) -> None:
        """Walk every drive to OPERATION ENABLED, then arm the watch. On a bus other than virtual
        only with real_bus. A drive that does not confirm is a MasterError (the caller disables
        the others)."""
        if not self.link.config.is_virtual and not real_bus:
            raise MasterError(f"refusing to enable drives on interface {self.link.config.interface!r} "
                              "without --real-bus")
        for node in self.nodes:
            self._walk(node, "OPERATION ENABLED")
        self._feedback_in_cycle[:] = 0
        self._feedback_missing[:] = 0
        self._armed_feedback[:] = self.feedback_count
        self._armed_syncs = self.sync_count
        # the heartbeat consumers start now: a drive configured early has had its heartbeat
        # running since, one configured last may not have sent its first yet
        now = self.link.clock()
        self.last_heartbeat_s[:] = np.where(np.isnan(self.last_heartbeat_s), now,
                                            np.maximum(np.nan_to_num(self.last_heartbeat_s, nan=now), now))
        self._pending = []
        self.armed = True

    def disable(self) -> list[str]:
        """Every drive that can be back to SWITCH ON DISABLED (the brakes hold the axes): a
        best effort for the end of a run, also after a failure. Returns what did not work."""
        self.armed = False
        problems = []
        for node in self.nodes:
            if self.state_of(node) in ("FAULT", "FAULT REACTION ACTIVE", "SWITCH ON DISABLED", "NOT READY TO SWITCH ON",
                                       "UNKNOWN"):
                continue
            try:
                self._walk(node, "SWITCH ON DISABLED")
            except MasterError as exc:
                problems.append(str(exc))
                self.events.append({"t_s": self.link.clock(), "what": f"disable: {exc}"})
        return problems

    def _walk(self, node: BaseNode402, target: str) -> None:
        for _ in range(8):  # the longest path has four transitions
            state = node.state
            if state == target:
                return
            step = target if (state, target) in State402.TRANSITIONTABLE else State402.next_state_indirect(state)
            cw = State402.TRANSITIONTABLE.get((state, step))
            if cw is None or step is None:
                raise MasterError(f"drive {node.id}: no transition from {state} towards {target}")
            node.controlword = cw
            self._confirm(node, step, cw)
        raise MasterError(f"drive {node.id}: cannot reach {target} (stuck in {node.state})")

    def _confirm(self, node: BaseNode402, expected: str, cw: int) -> None:
        """The statusword TPDO shows ``expected``, or one SDO read says why not (MasterError)."""
        deadline = time.monotonic() + (0.0 if self.link.config.simulated else self.confirm_timeout_s)
        while True:
            self.link.pump()  # virtual: the answer is already in; a real bus: receive (recv timeout)
            if node.state == expected:
                return
            if time.monotonic() >= deadline:
                break
            if self.idle is not None:
                self.idle()
            elif getattr(self.link, "receive_thread", False):
                time.sleep(2e-4)  # the receive thread delivers the TPDO
        cob = node.tpdo_pointers[0x6041].pdo_parent.cob_id if 0x6041 in node.tpdo_pointers else None
        seen = f"0x{node.statusword:04X} ({node.state})"
        try:
            sw = int(node.sdo[0x6041].raw)
            by_sdo = f"0x{sw:04X} ({cia402.decode_statusword(sw) or 'no state'})"
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
            by_sdo = f"no answer ({exc})"
        tpdo = f"TPDO 0x{cob:03X}" if cob is not None else "no statusword TPDO"
        raise MasterError(f"drive {node.id}: controlword 0x{cw:04X} towards {expected} not confirmed: {tpdo} "
                          f"shows {seen}, 0x6041 by SDO reads {by_sdo}")

    def states(self) -> list[str]:
        """Each drive's state as its last statusword TPDO showed it ("UNKNOWN" before any; no SDO)."""
        return [self.state_of(node) for node in self.nodes]

    @staticmethod
    def state_of(node: BaseNode402) -> str:
        sw = node.tpdo_values.get(0x6041)
        if sw is None:
            return "UNKNOWN"
        return next((state for state, (mask, bits) in State402.SW_MASK.items() if sw & mask == bits), "UNKNOWN")

    # --- cyclic exchange ----------------------------------------------------------------------
    def send_setpoints(self, q_rad, qd_rad_s, tau_nm) -> None:
        """One RPDO2 (position, velocity offset) and RPDO3 (torque offset) per axis."""
        rated = self.rated_nm
        for j, (rp2, rp3, pos, o_pos, vel, o_vel, tau, o_tau) in enumerate(self._setpoint_vars):
            pos(rp2.data, o_pos, to_increments(q_rad[j], POSITION_UNIT_RAD))
            vel(rp2.data, o_vel, to_increments(qd_rad_s[j], VELOCITY_UNIT_RAD_S))
            tau(rp3.data, o_tau, to_increments(tau_nm[j], rated[j] * 1e-3, INT16_MIN, INT16_MAX))
            rp2.transmit()
            rp3.transmit()

    def sync(self) -> None:
        """SYNC (SyncProducer), then the watch (module docstring): on a cause, quick stop."""
        if self._bus_off():
            return
        ctl = self.link.controllers["master"]
        if ctl.bus_off_count > self._bus_offs_seen:  # back from bus-off (CiA 301's 0x8140)
            self._bus_offs_seen = ctl.bus_off_count
            self.events.append({"t_s": self.link.clock(), "what": "the master's controller recovered from bus-off",
                                "code": f"0x{EMCY_BUS_OFF_RECOVERED:04X}"})
        self.network.sync.transmit()
        if self._bus_off():
            return
        self.sync_count += 1
        if self.stopping:
            self._pending = []
            if self._quick_stop_unsent:
                self._send_quick_stop()
            return
        if not self.armed:
            return
        self._watch()
        if self._pending:
            self._react()

    def _bus_off(self) -> bool:
        """Whether the master's controller is bus-off; the first time while armed, the cause."""
        if "master" not in self.link.bus_off:
            return False
        if self.armed and not self.stopping:
            ctl = self.link.controllers["master"]
            self._cause(None, f"the master's CAN controller is bus-off (TEC {ctl.tec} after "
                              f"{ctl.error_frames} error frames)", bus="BUS OFF")
            self._react()
        return True

    def _watch(self) -> None:
        now = self.link.clock()
        fb = self._feedback_in_cycle
        threaded = getattr(self.link, "receive_thread", False)
        if threaded and self.link.receive_error is not None:
            self._cause(None, self.link.receive_error)
        syncs = self.sync_count - self._armed_syncs
        for j, node in enumerate(self.nodes):
            state = node.state
            if state != "OPERATION ENABLED":
                self._cause(j, f"statusword 0x{node.statusword:04X}: {state}", state=state,
                            statusword=f"0x{node.statusword:04X}")
            if threaded:
                answers = self.feedback_count[j] - self._armed_feedback[j]
                if answers > syncs + 1:
                    self._cause(j, f"{answers} position feedbacks (TPDO2) for {syncs} SYNCs since enabling: "
                                   "a SYNC the master did not send")
            elif fb[j] > 1:
                self._cause(j, f"{fb[j]} position feedbacks (TPDO2) for one SYNC: a SYNC the master did not send")
            self._feedback_missing[j] = self._feedback_missing[j] + 1 if fb[j] == 0 else 0
            if self._feedback_missing[j] >= self.loss_limit_cycles:
                self._cause(j, f"no position feedback (TPDO2 0x{node.tpdo[2].cob_id:03X}) for "
                               f"{self._feedback_missing[j]} SYNCs")
            if self.heartbeat_period_s > 0 and now - self.last_heartbeat_s[j] > \
                    HEARTBEAT_TIMEOUT_PERIODS * self.heartbeat_period_s:
                self._cause(j, f"heartbeat of drive {node.id} lost (none for "
                               f"{(now - self.last_heartbeat_s[j]) * 1e3:.0f} ms)", code=EMCY_HEARTBEAT)
        fb[:] = 0

    def _cause(self, j: int | None, what: str, code: int | None = None, **extra) -> None:
        node_id = self.nodes[j].id if j is not None else None
        prefix = f"drive {node_id}: " if node_id is not None and not what.startswith("heartbeat") else ""
        self._pending.append({"t_s": self.link.clock(), "node_id": node_id, "what": prefix + what,
                              "code": f"0x{code:04X}" if code is not None else None, **extra})

    def _react(self) -> None:
        causes = sorted(self._pending, key=lambda c: c["t_s"])
        self._pending = []
        self.stop = {**causes[0], "t_stop_s": self.link.clock(), "causes": causes}
        self.quick_stop_all(causes[0]["what"])

    def quick_stop_all(self, why: str) -> None:
        """Quick stop (controlword 0x02 by RPDO1) to every axis, whatever it last reported."""
        self.stopping = True
        self.armed = False
        self.events.append({"t_s": self.link.clock(), "what": f"master quick stop: {why}"})
        self._quick_stop_unsent = True
        if "master" not in self.link.bus_off:
            self._send_quick_stop()

    def _send_quick_stop(self) -> None:
        self._quick_stop_unsent = False
        for node in self.nodes:
            node.controlword = QUICK_STOP_CW

    def _on_feedback(self, j: int, pdo) -> None:
        _, st, offset = self._feedback_codec[j]
        self.position_actual_rad[j] = st.unpack_from(pdo.data, offset)[0] * POSITION_UNIT_RAD
        self.feedback_count[j] += 1
        self._feedback_in_cycle[j] += 1

    def _on_emcy(self, j: int, entry) -> None:
        record = {"t_s": self.link.clock(), "node_id": self.nodes[j].id, "code": f"0x{entry.code:04X}",
                  "register": entry.register, "description": entry.get_desc()}
        self.emcy.append(record)
        if entry.code != 0 and self.armed:  # 0x0000: error reset or no error
            self._cause(j, f"EMCY 0x{entry.code:04X} ({entry.get_desc() or 'no description'}), error register "
                           f"0x{entry.register:02X}", code=entry.code)

    def _on_heartbeat(self, j: int, state: int) -> None:
        self.heartbeats[j] += 1
        self.last_heartbeat_s[j] = self.link.clock()
        if self.armed and state != NMT_OPERATIONAL:
            name = canopen.nmt.NMT_STATES.get(state, f"0x{state:02X}")
            self._cause(j, f"heartbeat reports NMT state {name}", nmt=name)
