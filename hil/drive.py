"""The CiA 402 drive emulator: one per axis, on the drive station's side of the bus.

Each drive is a ``canopen.LocalNode`` built from the shipped EDS (``hil/drive402.eds``): that
gives the SDO server, NMT slave, heartbeat producer (0x1017) and EMCY producer. On top of it:

- the CiA 402 state machine of ``hil.cia402`` (controlword 0x6040 by SDO or RPDO1, statusword
  0x6041 in the event-driven TPDO1);
- modes CSP, CSV and CST (0x6060/0x6061). The synchronous RPDOs (target position 0x607A with
  velocity offset 0x60B1, torque offset 0x60B2) are latched at SYNC as the setpoint for one bus
  cycle later; between two setpoints the 400 us loop interpolates the position with a cubic
  Hermite (knot slopes: the velocity offsets), the velocity and torque offsets linearly; a
  target outside the software position limits 0x607D is refused (as a missing setpoint: the
  demand never jumps to the limit) with statusword bit 11 and EMCY 0x8612;
- the profile modes PP, PV and HM (``hil.profiles``): a trajectory generator on the same loop,
  no SYNC watchdog; a mode switch while moving starts the new mode from the present demand; the
  position values (0x6064, 0x607A, 0x607D) are taken from the home position once homed;
- the internal loop, every 400 us: ``waiter_env.control.CascadedPD`` (position P -> velocity PI,
  gains 0x2010-0x2014 written by SDO) plus the torque offset, limited to 0x6072;
- faults: a following error beyond 0x6065 for longer than 0x6066 (EMCY 0x8611), SYNC or the
  cyclic RPDOs missing for 0x2020 cycles (EMCY 0x8250, reaction 0x2021: quick stop or fault),
  an injected hardware fault (EMCY 0x5000), a lost heartbeat of a node in 0x1016 (EMCY 0x8130, reaction
  0x6007), a SYNC within a quarter of 0x1006 of the last with no setpoint between them, a duplicate
  (EMCY 0x8700, ignored). The fault reaction (0x605E) and the quick stop (0x605A) ramp the speed
  down at 0x6084 or 0x6085.
- transport jitter, as real drives tolerate it: a SYNC that comes early (after its setpoints, as
  from a master or bridge that sent a burst of cycles) or late starts the next interpolation
  segment where the demand is at that moment, never jumping back to the last knot; without
  0x60B1 mapped, the position is interpolated linearly (CiA 402's sub-mode 0 of 0x60C0).
- ``engage_holding_brake``: commissioning starts the axis loop before any master enables the
  drive, so the brake holds the arm from power-up.
- the holding brake: whenever the drive is not energised (and after a ramp reached standstill)
  the brake holds the axis where it engaged. The plant has no brake, so the emulator applies the
  brake's torque: a stiff hold about the engage position on top of the last torque offset.

Frames of the wrong length or with an unknown COB-ID are counted (0x2030, 0x2031) and ignored by
``DriveStation``; nothing a frame carries can raise out of a drive.

What canopen's ``LocalNode`` leaves out of CiA 301, ``hil.node.DriveNode`` adds: every SDO download is
checked against the EDS (sub-index, LowLimit/HighLimit, the PDO rules) and refused with the
standard's abort code; no SDO in STOPPED; NMT reset node / reset communication restore the
power-on values, send the boot-up message and enter PRE-OPERATIONAL. The drive adds the TPDO
event timer and inhibit time (0x18xx:05/03), the heartbeat consumer (0x1016, reaction 0x6007)
and the SYNC period check (0x1006). ``IsolatingNotify`` runs every subscriber of a frame even
when one raises, so one drive's bad state never silences the others.
"""
from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field

import canopen
import can
import numpy as np
from canopen.pdo.base import PdoMap
from canopen.sdo import SdoAbortedError

from waiter_env.control import CascadedPDGains, ControlError

from . import cia402, profiles
from .bus import SyncNetwork
from .node import (ABORT_INCOMPATIBLE, ABORT_MAX_BELOW_MIN, ABORT_NO_SUBINDEX, ABORT_NOT_IN_OD,  # noqa: F401
                   ABORT_NOT_MAPPABLE, ABORT_PDO_LENGTH, ABORT_UNSUPPORTED_ACCESS, ABORT_VALUE_HIGH,
                   ABORT_VALUE_LOW, ABORT_VALUE_RANGE, NMT_COB_ID, NMT_RESET_COMMUNICATION, NMT_RESET_NODE,
                   SDO_STATES, DriveNode)
from .units import (ACCEL_UNIT_RAD_S2, EDS_PATH, EMCY_DRIVE_HARDWARE, EMCY_FOLLOWING_ERROR, EMCY_HEARTBEAT,
                    EMCY_NO_ERROR, EMCY_PARAMETER, EMCY_RPDO_TIMEOUT, EMCY_SYNC, ERR_REG_COMMUNICATION,
                    ERR_REG_GENERIC, ERR_REG_PROFILE, INT16_MAX, INT16_MIN, POSITION_UNIT_RAD,
                    VELOCITY_UNIT_RAD_S, to_increments)

logger = logging.getLogger(__name__)

BRAKE_BANDWIDTH_RAD_S = 150.0
SYNC_COB_ID = 0x80
CYCLIC_SETPOINTS = (0x607A, 0x60B1, 0x60B2, 0x60FF, 0x6071)
EARLY_SYNC_FRACTION = 0.25  # a SYNC sooner than this part of 0x1006 after the last is ignored (EMCY 0x8700)


class IsolatingNotify:
    """A ``canopen.Network`` mix-in whose ``notify`` runs every subscriber of a frame even when one
    raises (canopen's own loop ends at the first exception, so one node's failure would silence
    the nodes subscribed after it). A failure is handed to the node's ``rejected`` hook."""

    def notify(self, can_id: int, data, timestamp: float) -> None:
        for callback in tuple(self.subscribers.get(can_id, ())):
            try:
                callback(can_id, data, timestamp)
            except Exception as exc:  # noqa: BLE001 - any subscriber's failure is that node's alone
                node = owner_of(callback)
                hook = getattr(node, "rejected", None)
                if hook is not None:
                    hook(can_id, bytes(data), exc)
                else:
                    logger.warning("frame 0x%03X: %s failed: %s", can_id, callback, exc)
        self.scanner.on_message_received(can_id)


def owner_of(callback):
    """The node a network subscriber belongs to (a PDO map's node, or the bound method's object)."""
    obj = getattr(callback, "__self__", None)
    if isinstance(obj, PdoMap):
        return obj.pdo_node.node
    return getattr(obj, "node", obj) if isinstance(obj, DriveEmulator) else obj


@dataclass
class DriveCounters:
    """What a drive ignored or missed (also readable by SDO at 0x2030-0x2032)."""

    malformed: int = 0
    unknown_cob_id: int = 0
    missed_cycles: int = 0
    syncs: int = 0
    rpdos: int = 0
    early_syncs: int = 0
    resyncs: int = 0  # SYNCs off the interpolation period (early or late) the interpolation resynchronised to

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class DriveEvent:
    """A state change or fault of a drive, for the harness's record."""

    t_s: float
    node_id: int
    what: str
    code: int = 0

    def as_dict(self) -> dict:
        return {"t_s": self.t_s, "node_id": self.node_id, "what": self.what, "code": f"0x{self.code:04X}"}


@dataclass
class _Knot:
    pos_rad: float = 0.0
    vel_rad_s: float = 0.0
    tau_nm: float = 0.0


@dataclass
class _Params:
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
class _EventTpdo:
    """An event-driven TPDO (transmission type 254/255) and its timers, s of the drive's time."""

    pdo: PdoMap
    timer_s: float
    inhibit_s: float
    last: bytes | None = None
    due_s: float = np.inf
    earliest_s: float = -np.inf
    pending: bool = False


class AxisLoop:
    """The law of ``waiter_env.control.CascadedPD`` for one axis, in scalar arithmetic (a numpy call
    per axis and step would cost more than the plant): kv (qd_ref + kp (q_ref - q) - qd) plus a
    clamped velocity integral. The gains are validated by ``CascadedPDGains.check_stable``."""

    def __init__(self, gains: CascadedPDGains, dt_s: float):
        gains.check_stable(dt_s)
        self.kp, self.kv = float(gains.kp_pos_1_s[0]), float(gains.kv_nm_s_rad[0])
        self.ki, self.limit = float(gains.ki_vel_nm_rad[0]), float(gains.integral_limit_nm[0])
        self.dt_s = dt_s
        self.integral_nm = 0.0

    def torque(self, q_ref: float, qd_ref: float, q: float, qd: float) -> float:
        e_v = qd_ref + self.kp * (q_ref - q) - qd
        if self.ki > 0.0:
            self.integral_nm = min(max(self.integral_nm + self.ki * e_v * self.dt_s, -self.limit), self.limit)
            return self.kv * e_v + self.integral_nm
        return self.kv * e_v


def pdo_codec(pdo) -> list[tuple[int, struct.Struct, int]]:
    """(index, struct, byte offset) of each object mapped in a PDO (byte-aligned mappings)."""
    out = []
    for var in pdo.map:
        if var.offset % 8 or var.length != len(var.od):
            raise ValueError(f"{pdo.name}: mapping of 0x{var.index:04X} is not byte-aligned")
        out.append((var.index, var.od.STRUCT_TYPES[var.od.data_type], var.offset // 8))
    return out


class DriveEmulator:
    """One emulated CiA 402 servo drive on ``network`` (the drive station's network).

    Args:
        node_id: CANopen node id (1..127).
        network: the canopen network of the drive station.
        dt_s: the internal loop period, s (the plant step, 400 us).
        q0_rad: the axis position at power-up (where the brake holds it), rad.
        clock: returns the current time, s (for the event record).
        od: the parsed EDS for this node id (``units.object_dictionaries``), or None to parse it.

    The drive's timers (TPDO event timer and inhibit time, heartbeat consumer, SYNC period) run
    on its own loop time: ``dt_s`` per ``step``.
    """

    def __init__(self, node_id: int, network: canopen.Network, dt_s: float, q0_rad: float, clock=lambda: 0.0,
                 od=None):
        self.node = DriveNode(node_id, od if od is not None else str(EDS_PATH), on_nmt=self._on_nmt_command)
        self.id = node_id
        self.network = network
        self.dt_s = float(dt_s)
        self.clock = clock
        network.add_node(self.node)
        self.sm = cia402.StateMachine()
        self.p = _Params()
        self.counters = DriveCounters()
        self.events: list[DriveEvent] = []
        self.mode = cia402.MODE_CSP
        self.error_code = 0
        self._error_register = 0
        self.pd: AxisLoop | None = None
        self.q_rad, self.qd_rad_s, self.tau_nm = float(q0_rad), 0.0, 0.0
        self._brake_rad, self._hold_tau_nm = float(q0_rad), 0.0
        self._rx: dict[int, int] = {}
        self._fresh_objs: set[int] = set()
        self._cyclic_objs: set[int] = set()
        self._k0, self._k1 = _Knot(q0_rad), _Knot(q0_rad)
        self._table = None
        self._pending: _Knot | None = None  # a knot that came early, waiting for its segment
        self._phase_steps = 0
        self._steps_per_cycle = 5
        self._missed_in_row = 0
        self._since_sync_steps = 0
        self._fe_time_s = 0.0
        self._ramp_v, self._ramp_q = np.inf, float(q0_rad)
        self._target_vel, self._target_tau = 0.0, 0.0
        self._follows = self._at_target = self._limited = False
        self._t_s = 0.0  # the drive's own loop time
        self._last_sync_s: float | None = None
        self._event_tpdos: list[_EventTpdo] = []
        self._tpdo_wake_s = np.inf
        self._last_status_key = None
        self._consumers: dict[int, float] = {}  # heartbeat producer node id -> consumer time, s
        self._heard_s: dict[int, float] = {}  # producer -> when its last heartbeat came (monitoring started)
        self._hb_wake_s = np.inf
        self.heartbeat_ids: set[int] = set()
        self.frame = profiles.PositionFrame()
        self.profile = profiles.ProfileMotion(profiles.ProfileParams(), self.frame, self.dt_s, self._axis_limits,
                                              self._profile_event)
        self.node.validators.append(self._validate)
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.node.on_stored.append(self._on_stored)
        self.node.rejected = self._rejected
        network.subscribe(SYNC_COB_ID, self._on_sync)
        self._reload_parameters()
        self._load_pdo_maps()

    # --- power-up and NMT ---------------------------------------------------------------------
    def boot(self) -> None:
        """Power-up: boot-up message, then PRE-OPERATIONAL (heartbeat starts if 0x1017 > 0). What
        the dictionary holds now are the power-on values an NMT reset restores."""
        self.node.boot()

    def _on_nmt_command(self, command: int, before: str) -> None:
        state = self.node.nmt.state
        if command == NMT_RESET_NODE:
            self._reset_application()
        if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self._event(f"NMT {'reset node' if command == NMT_RESET_NODE else 'reset communication'}")
            self._reload_parameters()
        if state == "OPERATIONAL":
            self._load_pdo_maps()
            self._publish_status()
            return
        if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self._load_pdo_maps()
        if self.sm.state == cia402.OPERATION_ENABLED:  # leaving OPERATIONAL: the drive stops (CiA 402)
            self._quick_stop()

    def _reset_application(self) -> None:
        """NMT reset node: the application restarts; the power stage is off, the brake holds."""
        if self.sm.state in cia402.ENERGISED:
            self._event(f"{self.sm.state} -> {cia402.SWITCH_ON_DISABLED}")
        self.sm.state, self.sm.flags, self.sm.last_controlword = cia402.SWITCH_ON_DISABLED, 0, 0
        self._ramp_v = np.inf
        self._engage_brake(self.q_rad)
        self.error_code, self._error_register = 0, 0
        self.frame.home_rad = self.frame.offset_rad = 0.0  # the home is lost with the application
        self._rx, self._fresh_objs = {}, set()
        self._missed_in_row, self._fe_time_s, self._follows, self._at_target = 0, 0.0, False, False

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
        self._event_tpdos = [_EventTpdo(t, (t.event_timer or 0) * 1e-3, (t.inhibit_time or 0) * 1e-4)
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
        if index == 0x6065:
            p.fe_window_rad = value * POSITION_UNIT_RAD
        elif index == 0x6066:
            p.fe_timeout_s = value * 1e-3
        elif index == 0x605A:
            p.quick_stop_option = int(value)
            self.sm.quick_stop_option = int(value)
        elif index == 0x605E:
            p.fault_reaction = int(value)
        elif index == 0x6085:
            p.qs_decel_rad_s2 = value * ACCEL_UNIT_RAD_S2
        elif index == 0x6084:
            p.profile_decel_rad_s2 = value * ACCEL_UNIT_RAD_S2
        elif index == 0x6076:
            p.rated_torque_nm = value * 1e-3
        elif index == 0x6072:
            p.max_torque_permille = int(value)
        elif index == 0x607D:
            if subindex == 1:
                p.pos_min_rad = value * POSITION_UNIT_RAD
            elif subindex == 2:
                p.pos_max_rad = value * POSITION_UNIT_RAD
        elif index == 0x2020:
            p.loss_limit = max(1, int(value))
        elif index == 0x2021:
            p.loss_reaction = int(value)
        elif index == 0x6007:
            p.abort_connection = int(value)
        elif index == 0x6067:
            p.position_window_rad = value * POSITION_UNIT_RAD
        elif index == 0x1006:
            p.comm_cycle_s = value * 1e-6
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

    # --- state machine ----------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        before = self.sm.state
        rising_reset = (cw & cia402.FAULT_RESET_BIT) and not (self.sm.last_controlword & cia402.FAULT_RESET_BIT)
        if before == cia402.FAULT and rising_reset:
            self._clear_fault()
        after = self.sm.command(cw)
        if after != before:
            self._entered(before, after)
        elif after == cia402.OPERATION_ENABLED and self.mode in profiles.PROFILE_MODES:
            target = self._rx.get(0x607A)
            self.profile.controlword(cw, target * POSITION_UNIT_RAD if target is not None
                                     else self.frame.value(self.profile.pos_rad))
        self._publish_status()

    def _entered(self, before: str, after: str) -> None:
        self._event(f"{before} -> {after}")
        if after == cia402.OPERATION_ENABLED and before != cia402.QUICK_STOP_ACTIVE:
            self._enable()
        elif after == cia402.QUICK_STOP_ACTIVE:
            decel = self.p.profile_decel_rad_s2 if self.p.quick_stop_option in (1, 5) else self.p.qs_decel_rad_s2
            self._start_ramp(decel if self.p.quick_stop_option != 0 else np.inf)
        elif after not in cia402.ENERGISED and before in cia402.ENERGISED:
            self._engage_brake(self.q_rad)  # (between unenergised states the brake stays where it holds)

    def _axis_loop(self) -> AxisLoop:
        """The axis loop from the drive's own gains 0x2010-0x2014 (a ControlError if unstable)."""
        g = self.p.gains
        gains = CascadedPDGains(kp_pos_1_s=[g[0x2010]], kv_nm_s_rad=[g[0x2011]], ki_vel_nm_rad=[g[0x2012]],
                                integral_limit_nm=[g[0x2013] if g[0x2013] > 0 else np.inf],
                                inertia_kg_m2=[g[0x2014]] if g[0x2014] > 0 else None)
        return AxisLoop(gains, self.dt_s)

    def engage_holding_brake(self) -> None:
        """Commissioning: start the axis loop from the gains in the dictionary (0x2010-0x2014, as
        the commissioning wrote them) now, so that the holding brake holds the axis from power-up
        instead of only once a master first enables the drive. A ControlError if the gains are
        not stable at the 400 us loop; the loop is rebuilt from the dictionary at every enable."""
        if self.p.gains[0x2011] <= 0:
            raise ControlError(f"drive {self.id}: no velocity loop gain (0x2011) commissioned")
        self.pd = self._axis_loop()
        self._engage_brake(self.q_rad)

    def _enable(self) -> None:
        g = self.p.gains
        holding = self.pd
        try:
            self.pd = self._axis_loop()
        except ControlError as exc:
            self._event(f"gains refused: {exc}", EMCY_PARAMETER)
            self._raise_fault(EMCY_PARAMETER, ERR_REG_GENERIC)
            return
        if g[0x2011] <= 0:
            self._event("no velocity loop gain configured (0x2011)", EMCY_PARAMETER)
            self._raise_fault(EMCY_PARAMETER, ERR_REG_GENERIC)
            return
        if self.error_code:  # a communication error that stopped the drive: cleared on re-enabling
            self._event(f"error 0x{self.error_code:04X} cleared")
            self.error_code, self._error_register = 0, 0
            self._emcy(EMCY_NO_ERROR, 0)
        # bumpless start: the first knot is the actual position at rest, with the torque offset
        # received before enabling (the master pre-loads it), so the brake hands over smoothly
        tau0 = self._rx[0x60B2] * 1e-3 * self.p.rated_torque_nm if 0x60B2 in self._rx else self._hold_tau_nm
        if holding is not None and self.pd.ki > 0.0:
            # the loop held the axis (brake): the new loop's integral takes over what the brake's
            # position error, integral and offset carried beyond the pre-loaded torque offset, so the
            # torque is continuous at the hand-over (the demand starts at the actual position)
            limit = self.pd.limit
            held = holding.integral_nm + self._hold_tau_nm + holding.kv * holding.kp * (self._brake_rad - self.q_rad)
            self.pd.integral_nm = min(max(held - tau0, -limit), limit)
        self._k1 = _Knot(self.q_rad, 0.0, tau0)
        self._k0 = self._k1
        self._pending = None
        self._table = None
        self._hold_tau_nm = tau0
        self._fresh_objs = set()
        self._missed_in_row, self._since_sync_steps, self._fe_time_s = 0, 0, 0.0
        self._follows = self._at_target = self._limited = False
        self.sm.flags &= ~cia402.FOLLOWING_ERROR
        self.profile.start(self.mode, self.q_rad, 0.0, self.sm.last_controlword)

    def _set_mode(self, mode: int) -> None:
        if mode not in cia402.SUPPORTED_MODES:
            self._event(f"mode {mode} not supported, kept {self.mode}")
            return
        if mode != self.mode and self.sm.state == cia402.OPERATION_ENABLED:
            self._hand_over(mode)
        self.mode = mode
        self._publish_status()

    def _hand_over(self, mode: int) -> None:
        """A mode switch while enabled (moving or not): the new mode starts from the present
        demand, position and velocity (``hil.profiles``)."""
        if self.mode in profiles.PROFILE_MODES:
            pos, vel = self.profile.pos_rad, self.profile.vel_rad_s
        else:
            pos, vel, _ = self._demand_at(self._phase_steps)
        if mode in profiles.PROFILE_MODES:
            self.profile.start(mode, pos, vel, self.sm.last_controlword)
            return
        self._k1 = self._k0 = _Knot(pos, vel, self._hold_tau_nm)  # continues at vel until the next knot
        self._pending, self._table, self._phase_steps = None, None, self._steps_per_cycle
        self._fresh_objs, self._missed_in_row, self._since_sync_steps = set(), 0, 0

    def _status_flags(self) -> int:
        """The statusword's condition bits (7, 10, 12, 13) as the drive's state has them now."""
        st = self.sm.state
        flags = self.sm.flags & cia402.FOLLOWING_ERROR
        if st == cia402.OPERATION_ENABLED and self.mode in profiles.PROFILE_MODES:
            flags |= self.profile.status_bits(self.q_rad, self.qd_rad_s, self.p.position_window_rad)
        elif st == cia402.OPERATION_ENABLED:
            if self._follows:
                flags |= cia402.DRIVE_FOLLOWS
            if self._at_target:
                flags |= cia402.TARGET_REACHED
            if self._limited:
                flags |= cia402.INTERNAL_LIMIT
        elif st == cia402.QUICK_STOP_ACTIVE and not np.isfinite(self._ramp_v):
            flags |= cia402.TARGET_REACHED  # CiA 402, 6041h bit 10: set at the end of a quick stop
        # warning (bit 7): a cycle without setpoints, a following error inside its timeout, or a
        # communication error that is not a fault
        if self._missed_in_row or self._fe_time_s > 0.0 or (
                self.error_code and st not in (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE)):
            flags |= cia402.WARNING
        return flags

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

    def _send_event_tpdo(self, e: "_EventTpdo") -> None:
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

    # --- faults ------------------------------------------------------------------------------
    def _event(self, what: str, code: int = 0) -> None:
        self.events.append(DriveEvent(self.clock(), self.id, what, code))

    def _axis_limits(self) -> tuple[float, float]:
        """The software position limits 0x607D as axis positions (relative to the home position)."""
        return self.frame.limits(self.p.pos_min_rad, self.p.pos_max_rad)

    def _profile_event(self, what: str, code: int) -> None:
        self._event(what, code)
        if code:
            self._emcy(code, ERR_REG_GENERIC | ERR_REG_PROFILE)

    def _reference_limit(self, value_rad: float) -> None:
        """A CSP target outside 0x607D: refused (the interpolation extrapolates), statusword bit 11,
        EMCY 0x8612 once until a target within the limits comes."""
        if not self._limited:
            self._limited = True
            self._profile_event(f"target {value_rad:+.6f} rad outside 0x607D refused", profiles.EMCY_REFERENCE_LIMIT)

    def _emcy(self, code: int, register: int) -> None:
        """EMCY, where CiA 301 allows it: PRE-OPERATIONAL and OPERATIONAL (not STOPPED)."""
        if self.node.nmt.state in SDO_STATES:
            self.node.emcy.send(code, register)

    def _set_error(self, code: int, register: int) -> None:
        self.error_code, self._error_register = code, register | ERR_REG_GENERIC
        self._emcy(code, self._error_register)

    def _raise_fault(self, code: int, register: int) -> None:
        if self.sm.state in (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE):
            return
        before = self.sm.state
        self._set_error(code, register)
        energised = before in cia402.ENERGISED
        self.sm.fault()
        self._event(f"{before} -> {cia402.FAULT_REACTION_ACTIVE}", code)
        reaction = self.p.fault_reaction
        if energised and reaction in (1, 2):
            self._start_ramp(self.p.profile_decel_rad_s2 if reaction == 1 else self.p.qs_decel_rad_s2)
        else:
            self._finish_fault_reaction()
        self._publish_status()

    def _finish_fault_reaction(self) -> None:
        self._engage_brake(self.q_rad)
        self.sm.fault_reaction_done()
        self._event(f"{cia402.FAULT_REACTION_ACTIVE} -> {cia402.FAULT}", self.error_code)

    def _clear_fault(self) -> None:
        self.error_code, self._error_register = 0, 0
        self.sm.flags &= ~cia402.FOLLOWING_ERROR
        self._emcy(EMCY_NO_ERROR, 0)

    def inject_fault(self, code: int = EMCY_DRIVE_HARDWARE) -> None:
        """An internal drive fault (fault injection): EMCY, fault reaction, FAULT."""
        self._raise_fault(code, ERR_REG_GENERIC)

    def _comm_loss(self, what: str) -> None:
        self._event(what, EMCY_RPDO_TIMEOUT)
        if self.p.loss_reaction == 1:
            self._raise_fault(EMCY_RPDO_TIMEOUT, ERR_REG_COMMUNICATION)
            return
        if self.sm.state != cia402.OPERATION_ENABLED:
            return
        self._set_error(EMCY_RPDO_TIMEOUT, ERR_REG_COMMUNICATION)
        self._quick_stop()

    def _quick_stop(self) -> None:
        """The drive's own quick stop (as transition 11): the 0x605A reaction, recorded."""
        self.sm.state = cia402.QUICK_STOP_ACTIVE
        self._entered(cia402.OPERATION_ENABLED, cia402.QUICK_STOP_ACTIVE)
        self._publish_status()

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

    def _heartbeat_lost(self, node_id: int) -> None:
        """The heartbeat event (CiA 301) and the 0x6007 reaction (CiA 402: abort connection)."""
        self._event(f"heartbeat of node {node_id} lost", EMCY_HEARTBEAT)
        reaction = self.p.abort_connection
        if reaction == cia402.ABORT_FAULT:
            self._raise_fault(EMCY_HEARTBEAT, ERR_REG_COMMUNICATION)
            return
        if not self.error_code:
            self._set_error(EMCY_HEARTBEAT, ERR_REG_COMMUNICATION)
        if self.sm.state == cia402.OPERATION_ENABLED and reaction == cia402.ABORT_QUICK_STOP:
            self._quick_stop()
        elif self.sm.state in cia402.ENERGISED and reaction == cia402.ABORT_DISABLE_VOLTAGE:
            before = self.sm.state
            self.sm.state = cia402.SWITCH_ON_DISABLED
            self._ramp_v = np.inf
            self._entered(before, cia402.SWITCH_ON_DISABLED)
        self._publish_status()

    # --- bus events --------------------------------------------------------------------------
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

    def _on_sync(self, can_id, data, timestamp) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        period = self.p.comm_cycle_s
        # a duplicate comes right after its original, with no setpoint between them; an early
        # SYNC after fresh setpoints is the transport's jitter (a master or bridge that was
        # descheduled sends its cycles in a burst): a real cycle, which the interpolation
        # resynchronises to (``_latch``). Only an enabled drive judges it: outside OPERATION
        # ENABLED (or in a profile mode) there is no interpolation a duplicate could corrupt
        cyclic = self.sm.state == cia402.OPERATION_ENABLED and self.mode not in profiles.PROFILE_MODES
        if (period > 0 and self._last_sync_s is not None and cyclic
                and self._t_s - self._last_sync_s < EARLY_SYNC_FRACTION * period - 1e-9
                and not (self._cyclic_objs and self._cyclic_objs <= self._fresh_objs)):
            self._early_sync()
            return
        self._last_sync_s = self._t_s
        self.counters.syncs += 1
        self._since_sync_steps = 0
        if cyclic:
            self._latch()
        else:
            self._fresh_objs = set()  # the setpoints of this cycle are spent (a duplicate SYNC is told by none)
        for tpdo in self.cyclic_tpdos:
            if self.counters.syncs % tpdo.trans_type == 0:
                self._fill(tpdo)
                tpdo.transmit()
        self._publish_status()

    def _early_sync(self) -> None:
        """A SYNC well inside the communication cycle period 0x1006 (a duplicate): ignored, not
        latched as a cycle; the first one of an episode is an EMCY and a warning."""
        self.counters.early_syncs += 1
        if self.error_code == 0 and self.sm.state not in (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE):
            self._event(f"SYNC {1e3 * (self._t_s - self._last_sync_s):.2f} ms after the last "
                        f"(0x1006: {1e3 * self.p.comm_cycle_s:.2f} ms) ignored", EMCY_SYNC)
            self._set_error(EMCY_SYNC, ERR_REG_COMMUNICATION)
            self._publish_status()

    def _latch(self) -> None:
        """The setpoints received since the last SYNC become the knot one bus cycle ahead. An
        object whose RPDO did not come is extrapolated (position at the last knot's velocity) or
        held (velocity and torque offsets), and the cycle counts as missed.

        The segments run on the drive's own cadence, a jitter buffer as real drives keep one: a
        knot that comes early (SYNC before the segment's end) waits for the end of the segment;
        one that comes on time or late starts its segment at once, a late one from where the
        demand is then (continuous in position and velocity, never back to the last knot); a
        second knot while one waits starts the waiting one at once. In lock-step every SYNC
        comes on time and each segment starts at its SYNC."""
        phase = self._phase_steps
        last = self._pending if self._pending is not None else self._k1
        T, rx, fresh = self.p.cycle_s, self._rx, self._fresh_objs
        rated = self.p.rated_torque_nm
        lo, hi = self._axis_limits()
        if 0x607A in fresh and not lo <= self.frame.axis(rx[0x607A] * POSITION_UNIT_RAD) <= hi:
            self._reference_limit(rx[0x607A] * POSITION_UNIT_RAD)  # refused: as if it had not come
            fresh.discard(0x607A)
        elif 0x607A in fresh:
            self._limited = False
        pos = self.frame.axis(rx[0x607A] * POSITION_UNIT_RAD) if 0x607A in fresh else last.pos_rad + last.vel_rad_s * T
        pos = min(max(pos, lo), hi)
        if self._linear:  # no velocity offset mapped: the segment's slope (CiA 402 linear interpolation)
            vel = (pos - last.pos_rad) / T if 0x607A in fresh else last.vel_rad_s
        else:
            vel = rx[0x60B1] * VELOCITY_UNIT_RAD_S if 0x60B1 in fresh else last.vel_rad_s
        tau = rx[0x60B2] * 1e-3 * rated if 0x60B2 in fresh else last.tau_nm
        if 0x60FF in fresh:
            self._target_vel = rx[0x60FF] * VELOCITY_UNIT_RAD_S
        if 0x6071 in fresh:
            self._target_tau = rx[0x6071] * 1e-3 * rated
        knot = _Knot(pos, vel, tau)
        n = self._steps_per_cycle
        if self._pending is not None:  # early again: the waiting knot starts now, this one waits
            self._start_segment(self._pending, resync=True)
            self._pending = knot
        elif phase >= n or self._k0 is self._k1:  # on time, late, or the first knot after enabling
            self._start_segment(knot, resync=phase != n and self._k0 is not self._k1)
        else:
            self._pending = knot
        k1 = knot
        complete = self._cyclic_objs <= fresh
        self._fresh_objs = set()
        self._follows = complete
        # csp target reached (6041h bit 10): the demand is at rest and the axis within 0x6067
        self._at_target = (self.mode == cia402.MODE_CSP and k1.vel_rad_s == 0.0 and k1.pos_rad == last.pos_rad
                           and abs(k1.pos_rad - self.q_rad) <= self.p.position_window_rad)
        if complete:
            self._missed_in_row = 0
            return
        self.counters.missed_cycles += 1
        self._missed_in_row += 1
        if self._missed_in_row >= self.p.loss_limit:
            self._comm_loss(f"RPDO missing for {self._missed_in_row} cycles")

    # --- the 400 us loop ---------------------------------------------------------------------
    def step(self, q_rad: float, qd_rad_s: float) -> float:
        """One loop period: read the axis, return the motor torque, N m."""
        self._t_s = t = self._t_s + self.dt_s
        if t + 1e-9 >= self._tpdo_wake_s:
            self._tpdo_timers()
        if t + 1e-9 >= self._hb_wake_s:
            self._heartbeat_timeouts()
        self.q_rad, self.qd_rad_s = q_rad, qd_rad_s
        state = self.sm.state
        if state == cia402.OPERATION_ENABLED:
            tau = self._operate(q_rad, qd_rad_s)
        elif state in (cia402.QUICK_STOP_ACTIVE, cia402.FAULT_REACTION_ACTIVE) and np.isfinite(self._ramp_v):
            tau = self._ramp(q_rad, qd_rad_s)
        else:
            tau = self._brake(q_rad, qd_rad_s)
        limit = self.p.tau_limit_nm
        self.tau_nm = min(max(tau, -limit), limit)
        return self.tau_nm

    def _reference(self) -> tuple[float, float, float]:
        """The demand (position, velocity, torque) of this loop step between the two knots."""
        i = self._phase_steps
        if i == self._steps_per_cycle and self._pending is not None:  # the segment's end: the waiting knot
            self._start_segment(self._pending, resync=False)
            self._pending = None
            i = 0
        self._phase_steps = i + 1
        return self._demand_at(i)

    def _start_segment(self, knot: _Knot, resync: bool) -> None:
        """The next interpolation segment, towards ``knot``, from the last knot or (``resync``)
        from the demand at this moment."""
        if resync:
            self._k0 = _Knot(*self._demand_at(self._phase_steps))
            self.counters.resyncs += 1
        else:
            self._k0 = self._k1
        self._k1 = knot
        self._phase_steps = 0
        self._table = None

    def _demand_at(self, i: int) -> tuple[float, float, float]:
        """The demand ``i`` loop steps after the last SYNC."""
        if i < self._steps_per_cycle:
            if self._table is None:
                self._table = self._interpolate()
            return self._table[i]
        k1 = self._k1  # SYNC is late: continue at the last knot's velocity
        dt = (i - self._steps_per_cycle) * self.dt_s
        return k1.pos_rad + k1.vel_rad_s * dt, k1.vel_rad_s, k1.tau_nm

    @property
    def _linear(self) -> bool:
        """CSP without a velocity offset (0x60B1) in the cyclic RPDOs: linear interpolation."""
        return self.mode == cia402.MODE_CSP and 0x60B1 not in self._cyclic_objs

    def _interpolate(self) -> list[tuple[float, float, float]]:
        """The demands of the cycle's loop steps: cubic Hermite position (slopes: the velocity
        offsets), linear velocity and torque offsets; without 0x60B1 mapped, linear position at
        the segment's slope (CiA 402's linear interpolation, sub-mode 0 of 0x60C0), since a
        Hermite with zero slopes would stop the demand at every knot."""
        k0, k1, T, n = self._k0, self._k1, self.p.cycle_s, self._steps_per_cycle
        out = []
        if self._linear:
            slope = (k1.pos_rad - k0.pos_rad) / T
            for i in range(n):
                s = i / n
                out.append((k0.pos_rad + s * (k1.pos_rad - k0.pos_rad), slope, k0.tau_nm + s * (k1.tau_nm - k0.tau_nm)))
            return out
        for i in range(n):
            s = i / n
            s2, s3 = s * s, s * s * s
            pos = ((2 * s3 - 3 * s2 + 1) * k0.pos_rad + (s3 - 2 * s2 + s) * T * k0.vel_rad_s
                   + (-2 * s3 + 3 * s2) * k1.pos_rad + (s3 - s2) * T * k1.vel_rad_s)
            out.append((pos, k0.vel_rad_s + s * (k1.vel_rad_s - k0.vel_rad_s), k0.tau_nm + s * (k1.tau_nm - k0.tau_nm)))
        return out

    def _operate(self, q: float, qd: float) -> float:
        if self.mode in profiles.PROFILE_MODES:  # no SYNC watchdog: a profile mode needs no SYNC
            q_ref, v_ref = self.profile.step(q)
            self._check_following_error(q_ref - q)
            self._publish_status()
            return self._hold_tau_nm + self.pd.torque(q_ref, v_ref, q, qd)
        self._since_sync_steps += 1
        if self._since_sync_steps > self.p.loss_limit * self._steps_per_cycle:
            self._since_sync_steps = 0
            self._comm_loss(f"SYNC missing for {self.p.loss_limit} cycles")
            return self._stopping(q, qd)
        q_ref, v_ref, tau_ff = self._reference()
        self._hold_tau_nm = tau_ff
        if self.mode == cia402.MODE_CST:
            return self._target_tau + tau_ff
        if self.mode == cia402.MODE_CSV:
            return tau_ff + self.pd.torque(q, self._target_vel + v_ref, q, qd)
        self._check_following_error(q_ref - q)
        return tau_ff + self.pd.torque(q_ref, v_ref, q, qd)

    def _stopping(self, q: float, qd: float) -> float:
        """The torque once a communication loss stopped the drive (ramp, or the brake)."""
        state = self.sm.state
        if state in (cia402.QUICK_STOP_ACTIVE, cia402.FAULT_REACTION_ACTIVE) and np.isfinite(self._ramp_v):
            return self._ramp(q, qd)
        return self._brake(q, qd)

    def _check_following_error(self, error_rad: float) -> None:
        if abs(error_rad) <= self.p.fe_window_rad:
            self._fe_time_s = 0.0
            return
        self._fe_time_s += self.dt_s
        if self._fe_time_s > self.p.fe_timeout_s + 1e-12:
            self.sm.flags |= cia402.FOLLOWING_ERROR
            self._event(f"following error {error_rad:+.4f} rad for {self._fe_time_s * 1e3:.1f} ms",
                        EMCY_FOLLOWING_ERROR)
            self._raise_fault(EMCY_FOLLOWING_ERROR, ERR_REG_GENERIC | ERR_REG_PROFILE)

    def _start_ramp(self, decel_rad_s2: float) -> None:
        """Quick stop or fault reaction: ramp the speed from its present value to 0."""
        self._ramp_decel = decel_rad_s2
        self._ramp_v = self.qd_rad_s if np.isfinite(decel_rad_s2) else np.inf
        self._ramp_q = self.q_rad
        if not np.isfinite(decel_rad_s2):
            self._ramp_done()

    def _ramp(self, q: float, qd: float) -> float:
        dv = self._ramp_decel * self.dt_s
        v = self._ramp_v
        v = v - dv if v > dv else (v + dv if v < -dv else 0.0)
        q_next = self._ramp_q + v * self.dt_s
        lo, hi = self._axis_limits()
        if not lo <= q_next <= hi:  # the demand stops at a limit
            q_next, v = min(max(q_next, lo), hi), 0.0
        self._ramp_v, self._ramp_q = v, q_next
        tau = self._hold_tau_nm + self._loop(self._ramp_q, v, q, qd)
        if v == 0.0:
            self._ramp_done()
        return tau

    def _ramp_done(self) -> None:
        self._ramp_v = np.inf
        self._engage_brake(self._ramp_q)
        if self.sm.state == cia402.FAULT_REACTION_ACTIVE:
            self._finish_fault_reaction()
        elif self.sm.state == cia402.QUICK_STOP_ACTIVE:
            self._event("quick stop: standstill")
            self.sm.quick_stop_done()
        self._publish_status()

    def _engage_brake(self, at_rad: float) -> None:
        self._brake_rad = at_rad

    def _brake(self, q: float, qd: float) -> float:
        if self.pd is None:
            return 0.0
        return self._hold_tau_nm + self._loop(self._brake_rad, 0.0, q, qd)

    def _loop(self, q_ref: float, v_ref: float, q: float, qd: float) -> float:
        if self.pd is None:
            return 0.0
        return self.pd.torque(q_ref, v_ref, q, qd)

    # --- readouts ----------------------------------------------------------------------------
    def status(self) -> dict:
        return {"node_id": self.id, "state": self.sm.state, "statusword": f"0x{self.sm.statusword:04X}",
                "error_code": f"0x{self.error_code:04X}", "nmt": self.node.nmt.state, **self.counters.as_dict()}


class StationNetwork(IsolatingNotify, SyncNetwork):
    """The drive station's network: a ``SyncNetwork`` whose frames reach every drive subscribed,
    whatever another drive's callback does."""


class DriveStation:
    """The drives' side of the bus: one network, six drives, and the frame check in front of them.

    A received frame whose COB-ID no drive listens to is counted (0x2031) on every drive; one
    of the wrong length for its service (SYNC 0/1, NMT 2, SDO 8 bytes, heartbeat 1) is counted
    (0x2030) on the drives it addresses; both are ignored. An RPDO's length is checked by each
    drive that receives it, against its own mapping.
    """

    def __init__(self, link, node_ids, dt_s: float, q0_rad, clock, ods=None):
        self.network = StationNetwork(link, "drives")
        self.network.bus = link.attach("drives", self.on_frame)
        ods = ods or {}
        self.drives = [DriveEmulator(n, self.network, dt_s, float(q), clock, ods.get(n))
                       for n, q in zip(node_ids, q0_rad)]
        self.by_id = {d.id: d for d in self.drives}
        self._routes: dict = {}

    def boot(self) -> None:
        for d in self.drives:
            d.boot()

    def _owners(self, can_id: int):
        """(drives addressed, allowed lengths or None) for a COB-ID, or None if no drive listens."""
        if can_id == SYNC_COB_ID:
            return self.drives, (0, 1)
        if can_id == NMT_COB_ID:
            return self.drives, (2,)
        node = can_id - 0x600
        if node in self.by_id:
            return [self.by_id[node]], (8,)
        drives = [d for d in self.drives if can_id in d.rpdo_lengths]
        if drives:
            return drives, None
        drives = [d for d in self.drives if can_id in d.heartbeat_ids]
        return (drives, (1,)) if drives else None

    def on_frame(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        owners = self._routes.get(cid, False)
        if owners is False:
            owners = self._routes[cid] = self._owners(cid)
        self._deliver(msg, owners)
        if cid == NMT_COB_ID or 0x600 < cid < 0x680:  # NMT and SDO writes change what the drives hear
            self._routes = {}

    def _deliver(self, msg: can.Message, owners) -> None:
        if owners is None or msg.is_remote_frame:
            for d in self.drives:
                d.counters.unknown_cob_id += 1
            return
        drives, lengths = owners
        if lengths is not None and len(msg.data) not in lengths:
            for d in drives:
                d.counters.malformed += 1
            return
        self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def step(self, q, qd) -> np.ndarray:
        """One 400 us loop of every drive: torques (n,) N m."""
        return np.array([d.step(a, b) for d, a, b in zip(self.drives, q.tolist(), qd.tolist())])

    def events(self) -> list[DriveEvent]:
        return sorted((e for d in self.drives for e in d.events), key=lambda e: (e.t_s, e.node_id))
