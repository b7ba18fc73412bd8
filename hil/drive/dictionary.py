"""The drive emulator's object dictionary side (CiA 301 on ``node.DriveNode``): what an SDO
write or read of an object means to the drive, the PDO maps and their transmission, the
heartbeat consumer.

- ``DriveDictionary._validate``: the drive's own value rules beyond the EDS limits (modes,
  homing methods, reactions, 0x607D min <= max, the SYNC and EMCY COB-IDs);
- ``_on_write`` / ``_param``: every parameter the loop uses, cached in SI units (``DriveParams``);
  ``_on_read``: the values the loop owns (statusword, position and velocity actual, counters);
- the PDOs: the maps read from the node's own dictionary (``_load_pdo_maps``), the received
  RPDOs decoded (``_on_rpdo``), the event-driven TPDOs sent on change with their event timer and
  inhibit time (0x18xx:05/03, ``_publish_status``, ``_tpdo_timers``);
- the heartbeat consumer 0x1016: monitoring starts with a producer's first heartbeat; a timeout
  is handed to ``reactions.FaultReactions._heartbeat_lost`` (reaction 0x6007).

A mix-in of ``emulator.DriveEmulator``: it works on the emulator's state.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np
from canopen.pdo.base import PdoMap
from canopen.sdo import SdoAbortedError

from .. import cia402
from ..units import (ACCEL_UNIT_RAD_S2, INT16_MAX, INT16_MIN, POSITION_UNIT_RAD, VELOCITY_UNIT_RAD_S,
                     to_increments)
from . import profiles
from .node import ABORT_MAX_BELOW_MIN, ABORT_VALUE_RANGE

SYNC_COB_ID = 0x80
CYCLIC_SETPOINTS = (0x607A, 0x60B1, 0x60B2, 0x60FF, 0x6071)
# the objects the loop caches (``DriveParams``): index -> (attribute, SI value of one increment) ...
SCALED = {0x6065: ("fe_window_rad", POSITION_UNIT_RAD), 0x6066: ("fe_timeout_s", 1e-3),
          0x6085: ("qs_decel_rad_s2", ACCEL_UNIT_RAD_S2), 0x6084: ("profile_decel_rad_s2", ACCEL_UNIT_RAD_S2),
          0x6076: ("rated_torque_nm", 1e-3), 0x6067: ("position_window_rad", POSITION_UNIT_RAD),
          0x1006: ("comm_cycle_s", 1e-6)}
# ... and index -> attribute of the integer options
OPTIONS = {0x605E: "fault_reaction", 0x6072: "max_torque_permille", 0x2021: "loss_reaction", 0x6007: "abort_connection"}


@dataclass
class DriveParams:
    """The object-dictionary values the loop uses, cached in SI units (updated on every write)."""

    fe_window_rad: float = 0.05
    fe_timeout_s: float = 0.01
    quick_stop_option: int = 2
    fault_reaction: int = 2
    qs_decel_rad_s2: float = 20.0
    profile_decel_rad_s2: float = 5.0
    rated_torque_nm: float = 1.0
    max_torque_permille: int = 4000
    tau_limit_nm: float = 4.0
    pos_min_rad: float = -np.inf
    pos_max_rad: float = np.inf
    loss_limit: int = 3
    loss_reaction: int = 0
    abort_connection: int = cia402.ABORT_QUICK_STOP
    position_window_rad: float = 1e-3
    comm_cycle_s: float = 0.0
    cycle_s: float = 0.002
    gains: dict = field(default_factory=lambda: {0x2010: 0.0, 0x2011: 0.0, 0x2012: 0.0, 0x2013: 0.0, 0x2014: 0.0})


@dataclass
class EventTpdo:
    """An event-driven TPDO (transmission type 254/255) and its timers, s of the drive's time."""

    pdo: PdoMap
    timer_s: float
    inhibit_s: float
    last: bytes | None = None
    due_s: float = np.inf
    earliest_s: float = -np.inf
    pending: bool = False


def pdo_codec(pdo) -> list[tuple[int, struct.Struct, int]]:
    """(index, struct, byte offset) of each object mapped in a PDO (byte-aligned mappings)."""
    out = []
    for var in pdo.map:
        if var.offset % 8 or var.length != len(var.od):
            raise ValueError(f"{pdo.name}: mapping of 0x{var.index:04X} is not byte-aligned")
        out.append((var.index, var.od.STRUCT_TYPES[var.od.data_type], var.offset // 8))
    return out


class DriveDictionary:
    """The object-dictionary hooks, PDOs and heartbeat consumer of ``DriveEmulator`` (a mix-in)."""

    def _load_pdo_maps(self) -> None:
        """(Re)read the PDO configuration from the node's own dictionary (as written by SDO)."""
        self.node.rpdo.read(from_od=False)
        self.node.tpdo.read(from_od=False)
        self.rpdo_lengths: dict[int, int] = {}
        self._codecs: dict[int, list] = {}
        for pdo in list(self.node.rpdo.map.values()) + list(self.node.tpdo.map.values()):
            if pdo.enabled:
                self._codecs[pdo.cob_id] = pdo_codec(pdo)
        for pdo in self.node.rpdo.map.values():
            pdo.callbacks = [self._on_rpdo] if pdo.enabled else []
            if pdo.enabled:
                self.rpdo_lengths[pdo.cob_id] = pdo.length // 8
        self._cyclic_objs = {i for pdo in self.node.rpdo.map.values() if pdo.enabled and (pdo.trans_type or 0) <= 240
                             for i, _, _ in self._codecs[pdo.cob_id] if i in CYCLIC_SETPOINTS}
        self.cyclic_tpdos = [t for t in self.node.tpdo.map.values() if t.enabled and 1 <= (t.trans_type or 0) <= 240]
        self.event_tpdos = [t for t in self.node.tpdo.map.values() if t.enabled and (t.trans_type or 0) >= 254]
        self._event_tpdos = [EventTpdo(t, (t.event_timer or 0) * 1e-3, (t.inhibit_time or 0) * 1e-4)
                             for t in self.event_tpdos]
        for e in self._event_tpdos:
            e.due_s = self._t_s + e.timer_s if e.timer_s > 0 else np.inf
        self._tpdo_wake_s = min((e.due_s for e in self._event_tpdos), default=np.inf)
        self._last_status_key = None

    def _reload_parameters(self) -> None:
        """Every parameter the loop caches, from the dictionary (power-up, NMT resets)."""
        for index in (0x6065, 0x6066, 0x605A, 0x605E, 0x6085, 0x6084, 0x6076, 0x6072, 0x2020, 0x2021, 0x6007,
                      0x6067, 0x1006, 0x2010, 0x2011, 0x2012, 0x2013, 0x2014, 0x6060, 0x6081, 0x6083, 0x607F,
                      0x606D, 0x607C, 0x6098, 0x609A, 0x2040):
            self._on_write(index, 0, None, None, self.node.value(index))
        for index, subs in ((0x607D, (1, 2)), (0x60C2, (1, 2)), (0x6099, (1, 2))):
            for sub in subs:
                self._param(index, sub, self.node.value(index, sub))
        self._configure_consumers()

    # --- object dictionary hooks -------------------------------------------------------------
    def _validate(self, index, subindex, od, value) -> None:
        """The drive's own value rules beyond the EDS limits (SdoAbortedError refuses the write)."""
        if index == 0x6060 and value not in cia402.SUPPORTED_MODES:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == 0x6098 and value not in profiles.HOMING_METHODS:  # a method this drive does not offer
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == 0x605A and value not in cia402.QUICK_STOP_OPTIONS:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == 0x605E and value not in cia402.FAULT_REACTION_OPTIONS:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == 0x607D and subindex in (1, 2):
            lo = value if subindex == 1 else self.node.value(0x607D, 1)
            hi = value if subindex == 2 else self.node.value(0x607D, 2)
            if hi < lo:
                raise SdoAbortedError(ABORT_MAX_BELOW_MIN)
        if index == 0x1005 and value != SYNC_COB_ID:  # a SYNC consumer on 0x080 only
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == 0x1014 and value & 0x7FFFFFFF != self.node.emcy.cob_id:
            raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _on_write(self, index, subindex, od, data, value=None) -> None:
        if value is None:
            value = od.decode_raw(data)
        if index == 0x6040:
            self._controlword(int(value))
        elif index == 0x6060:
            self._set_mode(int(value))
        elif index in (0x2010, 0x2011, 0x2012, 0x2013, 0x2014):
            self.p.gains[index] = float(value)
        elif index in CYCLIC_SETPOINTS:
            self._setpoint(index, int(value))
        else:
            self._param(index, subindex, value)

    def _on_stored(self, index, subindex, value) -> None:
        if 0x1400 <= index <= 0x1BFF and self.node.nmt.state == "OPERATIONAL":
            self._load_pdo_maps()  # a PDO created, destroyed or changed while running
        elif index == 0x1016:
            self._configure_consumers()

    def _setpoint(self, index: int, value: int) -> None:
        self._rx[index] = value
        self._fresh_objs.add(index)
        if index == 0x60FF:
            self.profile.target_velocity_rad_s = value * VELOCITY_UNIT_RAD_S
            if self.mode == profiles.MODE_PV:
                self._publish_status()  # bit 10 drops at once for a new target velocity

    def _param(self, index, subindex, value) -> None:
        p = self.p
        self.profile.p.update(index, subindex, value)  # the profile objects (0x6081-0x609A, 0x6084)
        if index in SCALED:
            name, unit = SCALED[index]
            setattr(p, name, value * unit)
        elif index in OPTIONS:
            setattr(p, OPTIONS[index], int(value))
        elif index == 0x605A:
            p.quick_stop_option = int(value)
            self.sm.quick_stop_option = int(value)
        elif index == 0x607D:
            if subindex == 1:
                p.pos_min_rad = value * POSITION_UNIT_RAD
            elif subindex == 2:
                p.pos_max_rad = value * POSITION_UNIT_RAD
        elif index == 0x2020:
            p.loss_limit = max(1, int(value))
        elif index == 0x60C2:
            value_, exponent = (value, self.node.value(0x60C2, 2)) if subindex == 1 else \
                (self.node.value(0x60C2, 1), value)
            p.cycle_s = value_ * 10.0 ** exponent
            self._steps_per_cycle = max(1, int(round(p.cycle_s / self.dt_s)))
            self._table = None
        p.tau_limit_nm = p.max_torque_permille * 1e-3 * p.rated_torque_nm

    def _on_read(self, index, subindex, od):
        if index == 0x6041:
            return self.sm.statusword
        if index in (0x6061, 0x6060):
            return self.mode
        if index == 0x6064:
            return to_increments(self.frame.value(self.q_rad), POSITION_UNIT_RAD)
        if index == 0x606C:
            return to_increments(self.qd_rad_s, VELOCITY_UNIT_RAD_S)
        if index == 0x6077:
            return self._torque_permille(self.tau_nm)
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return self._error_register
        if index == 0x2030:
            return self.counters.malformed
        if index == 0x2031:
            return self.counters.unknown_cob_id
        if index == 0x2032:
            return self.counters.missed_cycles
        if index in CYCLIC_SETPOINTS and index in self._rx:
            return self._rx[index]
        return None

    def _rejected(self, can_id: int, data: bytes, exc: Exception) -> None:
        """A frame one of this drive's callbacks could not digest: counted, recorded, ignored."""
        self.counters.malformed += 1
        self._event(f"frame 0x{can_id:03X} {data.hex()} ignored: {type(exc).__name__}: {exc}")

    def _torque_permille(self, tau_nm: float) -> int:
        return int(min(max(round(1000.0 * tau_nm / self.p.rated_torque_nm), INT16_MIN), INT16_MAX))

    # --- PDOs ------------------------------------------------------------------------------
    def _on_rpdo(self, pdo) -> None:
        codec = self._codecs.get(pdo.cob_id)
        if not pdo.enabled or codec is None:
            return
        if len(pdo.data) != self.rpdo_lengths[pdo.cob_id]:
            self.counters.malformed += 1  # CiA 301: an RPDO of the wrong length is not processed
            return
        if self.node.nmt.state != "OPERATIONAL":
            return
        self.counters.rpdos += 1
        data = pdo.data
        for index, st, offset in codec:
            value = st.unpack_from(data, offset)[0]
            if index == 0x6040:
                self._controlword(value)
            elif index == 0x6060:
                self._set_mode(value)
            elif index in CYCLIC_SETPOINTS:
                self._setpoint(index, value)

    def _publish_status(self) -> None:
        """Refresh the statusword flags; send the event-driven TPDOs whose data changed (CiA 301:
        transmission types 254/255, at most once per inhibit time), only in OPERATIONAL."""
        self.sm.flags = self._status_flags()
        key = (self.sm.statusword, self.mode)
        if key == self._last_status_key or self.node.nmt.state != "OPERATIONAL":
            return
        self._last_status_key = key
        for e in self._event_tpdos:
            self._fill(e.pdo)
            if bytes(e.pdo.data) != e.last:
                if self._t_s + 1e-9 >= e.earliest_s:
                    self._send_event_tpdo(e)
                else:
                    e.pending = True
                    self._tpdo_wake_s = min(self._tpdo_wake_s, e.earliest_s)

    def _send_event_tpdo(self, e: "EventTpdo") -> None:
        e.pdo.transmit()
        e.last = bytes(e.pdo.data)
        e.pending = False
        e.earliest_s = self._t_s + e.inhibit_s
        e.due_s = self._t_s + e.timer_s if e.timer_s > 0 else np.inf

    def _tpdo_timers(self) -> None:
        """The event timer (0x18xx:05) and a transmission held back by the inhibit time (0x18xx:03)."""
        if self.node.nmt.state == "OPERATIONAL":
            t = self._t_s + 1e-9
            for e in self._event_tpdos:
                if (e.pending and t >= e.earliest_s) or (t >= e.due_s and t >= e.earliest_s):
                    self._fill(e.pdo)
                    self._send_event_tpdo(e)
        self._tpdo_wake_s = min([e.earliest_s if e.pending else e.due_s for e in self._event_tpdos] or [np.inf])

    def _fill(self, tpdo) -> None:
        data = tpdo.data
        for index, st, offset in self._codecs[tpdo.cob_id]:
            value = self._on_read(index, 0, None)
            if value is None:
                value = self.node.value(index)
            st.pack_into(data, offset, value)

    # --- heartbeat consumer (0x1016) ---------------------------------------------------------
    def _configure_consumers(self) -> None:
        consumers = {}
        for sub in self.node.object_dictionary[0x1016].subindices:
            if sub:
                entry = self.node.value(0x1016, sub)
                node_id, time_ms = (entry >> 16) & 0x7F, entry & 0xFFFF
                if node_id and time_ms:
                    consumers[node_id] = time_ms * 1e-3
        for node_id in set(self._consumers) - set(consumers):
            self.network.unsubscribe(0x700 + node_id, self._on_heartbeat)
        for node_id in consumers:
            self.network.subscribe(0x700 + node_id, self._on_heartbeat)
        self._consumers = consumers
        self._heard_s = {n: t for n, t in self._heard_s.items() if n in consumers}
        self.heartbeat_ids = {0x700 + n for n in consumers}
        self._heartbeat_wake()

    def _heartbeat_wake(self) -> None:
        self._hb_wake_s = min((t + self._consumers[n] for n, t in self._heard_s.items()), default=np.inf)

    def _on_heartbeat(self, can_id, data, timestamp) -> None:
        node_id = can_id - 0x700
        if len(data) == 1 and node_id in self._consumers:
            self._heard_s[node_id] = self._t_s  # CiA 301: monitoring starts with the first heartbeat
            self._heartbeat_wake()

    def _heartbeat_timeouts(self) -> None:
        t = self._t_s + 1e-9
        for node_id, heard in list(self._heard_s.items()):
            if t >= heard + self._consumers[node_id]:
                del self._heard_s[node_id]  # a heartbeat event; monitoring resumes at the next one
                self._heartbeat_lost(node_id)
        self._heartbeat_wake()
