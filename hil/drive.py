"""The CiA 402 drive emulator: one per axis, on the drive station's side of the bus.

Each drive is a ``canopen.LocalNode`` built from the shipped EDS (``hil/drive402.eds``): that
gives the SDO server, NMT slave, heartbeat producer (0x1017) and EMCY producer. On top of it:

- the CiA 402 state machine of ``hil.cia402`` (controlword 0x6040 by SDO or RPDO1, statusword
  0x6041 in the event-driven TPDO1);
- modes CSP, CSV and CST (0x6060/0x6061). The synchronous RPDOs (target position 0x607A with
  velocity offset 0x60B1, torque offset 0x60B2) are latched at SYNC as the setpoint for one bus
  cycle later; between two setpoints the 400 us loop interpolates the position with a cubic
  Hermite (knot slopes: the velocity offsets), the velocity and torque offsets linearly;
- the internal loop, every 400 us: ``waiter_env.control.CascadedPD`` (position P -> velocity PI,
  gains 0x2010-0x2014 written by SDO) plus the torque offset, limited to 0x6072;
- faults: a following error beyond 0x6065 for longer than 0x6066 (EMCY 0x8611), SYNC or the
  cyclic RPDOs missing for 0x2020 cycles (EMCY 0x8250, reaction 0x2021: quick stop or fault),
  an injected hardware fault (EMCY 0x5530). The fault reaction (0x605E) and the quick stop
  (0x605A) ramp the speed down at 0x6084 or 0x6085.
- the holding brake: whenever the drive is not energised (and after a ramp reached standstill)
  the brake holds the axis where it engaged. The plant has no brake, so the emulator applies the
  brake's torque: a stiff hold about the engage position on top of the last torque offset.

Frames of the wrong length or with an unknown COB-ID are counted (0x2030, 0x2031) and ignored by
``DriveStation``; nothing a frame carries can raise out of a drive.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import canopen
import can
import numpy as np

from waiter_env.control import CascadedPDGains, ControlError

from . import cia402
from .units import (ACCEL_UNIT_RAD_S2, EDS_PATH, EMCY_DRIVE_HARDWARE, EMCY_FOLLOWING_ERROR, EMCY_PARAMETER,
                    EMCY_RPDO_TIMEOUT, ERR_REG_COMMUNICATION, ERR_REG_GENERIC, ERR_REG_PROFILE, INT16_MAX,
                    INT16_MIN, POSITION_UNIT_RAD, VELOCITY_UNIT_RAD_S, to_increments)

BRAKE_BANDWIDTH_RAD_S = 150.0
SYNC_COB_ID, NMT_COB_ID = 0x80, 0x000
CYCLIC_SETPOINTS = (0x607A, 0x60B1, 0x60B2, 0x60FF, 0x6071)


@dataclass
class DriveCounters:
    """What a drive ignored or missed (also readable by SDO at 0x2030-0x2032)."""

    malformed: int = 0
    unknown_cob_id: int = 0
    missed_cycles: int = 0
    syncs: int = 0
    rpdos: int = 0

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
    cycle_s: float = 0.002
    gains: dict = field(default_factory=lambda: {0x2010: 0.0, 0x2011: 0.0, 0x2012: 0.0, 0x2013: 0.0, 0x2014: 0.0})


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
    """

    def __init__(self, node_id: int, network: canopen.Network, dt_s: float, q0_rad: float, clock=lambda: 0.0,
                 od=None):
        self.node = canopen.LocalNode(node_id, od if od is not None else str(EDS_PATH))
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
        self._phase_steps = 0
        self._steps_per_cycle = 5
        self._missed_in_row = 0
        self._since_sync_steps = 0
        self._fe_time_s = 0.0
        self._ramp_v, self._ramp_q = 0.0, float(q0_rad)
        self._last_status_sent = None
        self._target_vel, self._target_tau = 0.0, 0.0
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        network.subscribe(SYNC_COB_ID, self._on_sync)
        network.subscribe(NMT_COB_ID, self._on_nmt)
        self._load_pdo_maps()

    # --- power-up and NMT ---------------------------------------------------------------------
    def boot(self) -> None:
        """Power-up: boot-up message, then PRE-OPERATIONAL (heartbeat starts if 0x1017 > 0)."""
        self.node.nmt.send_command(0x81)
        self.node.nmt.send_command(0x80)

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if self.node.nmt.state == "OPERATIONAL":
            self._load_pdo_maps()
            self._last_status_sent = None
            self._publish_status()
        elif self.sm.state == cia402.OPERATION_ENABLED:  # leaving OPERATIONAL: the drive stops (CiA 402)
            self._quick_stop()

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
            if pdo.enabled:
                pdo.callbacks = [self._on_rpdo]
                self.rpdo_lengths[pdo.cob_id] = pdo.length // 8
        self._cyclic_objs = {i for pdo in self.node.rpdo.map.values() if pdo.enabled and (pdo.trans_type or 0) <= 240
                             for i, _, _ in self._codecs[pdo.cob_id] if i in CYCLIC_SETPOINTS}
        self.cyclic_tpdos = [t for t in self.node.tpdo.map.values() if t.enabled and 1 <= (t.trans_type or 0) <= 240]
        self.event_tpdos = [t for t in self.node.tpdo.map.values() if t.enabled and (t.trans_type or 0) >= 254]
        p = self.node.sdo[0x60C2]
        self.p.cycle_s = p[1].raw * 10.0 ** p[2].raw
        self._steps_per_cycle = max(1, int(round(self.p.cycle_s / self.dt_s)))

    # --- object dictionary hooks -------------------------------------------------------------
    def _on_write(self, index, subindex, od, data) -> None:
        value = od.decode_raw(data)
        if index == 0x6040:
            self._controlword(int(value))
        elif index == 0x6060:
            self._set_mode(int(value))
        elif index in (0x2010, 0x2011, 0x2012, 0x2013, 0x2014):
            self.p.gains[index] = float(value)
        elif index in CYCLIC_SETPOINTS:
            self._rx[index] = int(value)
            self._fresh_objs.add(index)
        else:
            self._param(index, subindex, value)

    def _param(self, index, subindex, value) -> None:
        p = self.p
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
        p.tau_limit_nm = p.max_torque_permille * 1e-3 * p.rated_torque_nm

    def _on_read(self, index, subindex, od):
        if index == 0x6041:
            return self.sm.statusword
        if index == 0x6061:
            return self.mode
        if index == 0x6064:
            return to_increments(self.q_rad, POSITION_UNIT_RAD)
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
        self._publish_status()

    def _entered(self, before: str, after: str) -> None:
        self._event(f"{before} -> {after}")
        if after == cia402.OPERATION_ENABLED and before != cia402.QUICK_STOP_ACTIVE:
            self._enable()
        elif after == cia402.QUICK_STOP_ACTIVE:
            decel = self.p.profile_decel_rad_s2 if self.p.quick_stop_option in (1, 5) else self.p.qs_decel_rad_s2
            self._start_ramp(decel if self.p.quick_stop_option != 0 else np.inf)
        elif after not in cia402.ENERGISED:
            self._engage_brake(self.q_rad)

    def _enable(self) -> None:
        g = self.p.gains
        try:
            gains = CascadedPDGains(kp_pos_1_s=[g[0x2010]], kv_nm_s_rad=[g[0x2011]], ki_vel_nm_rad=[g[0x2012]],
                                    integral_limit_nm=[g[0x2013] if g[0x2013] > 0 else np.inf],
                                    inertia_kg_m2=[g[0x2014]] if g[0x2014] > 0 else None)
            self.pd = AxisLoop(gains, self.dt_s)
        except ControlError as exc:
            self._event(f"gains refused: {exc}", EMCY_PARAMETER)
            self._raise_fault(EMCY_PARAMETER, ERR_REG_GENERIC)
            return
        if g[0x2011] <= 0:
            self._event("no velocity loop gain configured (0x2011)", EMCY_PARAMETER)
            self._raise_fault(EMCY_PARAMETER, ERR_REG_GENERIC)
            return
        # bumpless start: the first knot is the actual position at rest, with the torque offset
        # received before enabling (the master pre-loads it), so the brake hands over smoothly
        tau0 = self._rx[0x60B2] * 1e-3 * self.p.rated_torque_nm if 0x60B2 in self._rx else self._hold_tau_nm
        self._k1 = _Knot(self.q_rad, 0.0, tau0)
        self._k0 = self._k1
        self._table = None
        self._hold_tau_nm = tau0
        self._fresh_objs = set()
        self._missed_in_row, self._since_sync_steps, self._fe_time_s = 0, 0, 0.0
        self.sm.flags &= ~cia402.FOLLOWING_ERROR

    def _set_mode(self, mode: int) -> None:
        if mode not in cia402.SUPPORTED_MODES:
            self._event(f"mode {mode} not supported, kept {self.mode}")
            return
        self.mode = mode

    def _publish_status(self) -> None:
        """Send the event-driven TPDOs when the statusword changed (only in OPERATIONAL)."""
        sw = self.sm.statusword
        if sw == self._last_status_sent or self.node.nmt.state != "OPERATIONAL":
            return
        self._last_status_sent = sw
        for tpdo in self.event_tpdos:
            self._fill(tpdo)
            tpdo.transmit()

    def _fill(self, tpdo) -> None:
        data = tpdo.data
        for index, st, offset in self._codecs[tpdo.cob_id]:
            value = self._on_read(index, 0, None)
            if value is not None:
                st.pack_into(data, offset, value)

    # --- faults ------------------------------------------------------------------------------
    def _event(self, what: str, code: int = 0) -> None:
        self.events.append(DriveEvent(self.clock(), self.id, what, code))

    def _raise_fault(self, code: int, register: int) -> None:
        if self.sm.state in (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE):
            return
        before = self.sm.state
        self.error_code, self._error_register = code, register
        self.node.emcy.send(code, register)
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
        self.node.emcy.reset()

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
        self.error_code, self._error_register = EMCY_RPDO_TIMEOUT, ERR_REG_COMMUNICATION
        self.node.emcy.send(EMCY_RPDO_TIMEOUT, ERR_REG_COMMUNICATION)
        self._quick_stop()

    def _quick_stop(self) -> None:
        """The drive's own quick stop (as transition 11): the 0x605A reaction, recorded."""
        self.sm.state = cia402.QUICK_STOP_ACTIVE
        self._entered(cia402.OPERATION_ENABLED, cia402.QUICK_STOP_ACTIVE)
        self._publish_status()

    # --- bus events --------------------------------------------------------------------------
    def _on_rpdo(self, pdo) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        self.counters.rpdos += 1
        data = pdo.data
        for index, st, offset in self._codecs[pdo.cob_id]:
            value = st.unpack_from(data, offset)[0]
            if index == 0x6040:
                self._controlword(value)
            elif index == 0x6060:
                self._set_mode(value)
            elif index in CYCLIC_SETPOINTS:
                self._rx[index] = value
                self._fresh_objs.add(index)

    def _on_sync(self, can_id, data, timestamp) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        self.counters.syncs += 1
        self._since_sync_steps = 0
        if self.sm.state == cia402.OPERATION_ENABLED:
            self._latch()
        for tpdo in self.cyclic_tpdos:
            if self.counters.syncs % tpdo.trans_type == 0:
                self._fill(tpdo)
                tpdo.transmit()

    def _latch(self) -> None:
        """The setpoints received since the last SYNC become the knot one bus cycle ahead. An
        object whose RPDO did not come is extrapolated (position at the last knot's velocity) or
        held (velocity and torque offsets), and the cycle counts as missed."""
        self._phase_steps = 0
        k1, T, rx, fresh = self._k1, self.p.cycle_s, self._rx, self._fresh_objs
        rated = self.p.rated_torque_nm
        pos = rx[0x607A] * POSITION_UNIT_RAD if 0x607A in fresh else k1.pos_rad + k1.vel_rad_s * T
        vel = rx[0x60B1] * VELOCITY_UNIT_RAD_S if 0x60B1 in fresh else k1.vel_rad_s
        tau = rx[0x60B2] * 1e-3 * rated if 0x60B2 in fresh else k1.tau_nm
        if 0x60FF in fresh:
            self._target_vel = rx[0x60FF] * VELOCITY_UNIT_RAD_S
        if 0x6071 in fresh:
            self._target_tau = rx[0x6071] * 1e-3 * rated
        self._k0 = k1
        self._k1 = _Knot(min(max(pos, self.p.pos_min_rad), self.p.pos_max_rad), vel, tau)
        self._table = None
        complete = self._cyclic_objs <= fresh
        self._fresh_objs = set()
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
        self._phase_steps += 1
        if i < self._steps_per_cycle:
            if self._table is None:
                self._table = self._interpolate()
            return self._table[i]
        k1 = self._k1  # SYNC is late: continue at the last knot's velocity
        dt = (i - self._steps_per_cycle) * self.dt_s
        return k1.pos_rad + k1.vel_rad_s * dt, k1.vel_rad_s, k1.tau_nm

    def _interpolate(self) -> list[tuple[float, float, float]]:
        """The demands of the cycle's loop steps: cubic Hermite position (slopes: the velocity
        offsets), linear velocity and torque offsets."""
        k0, k1, T, n = self._k0, self._k1, self.p.cycle_s, self._steps_per_cycle
        out = []
        for i in range(n):
            s = i / n
            s2, s3 = s * s, s * s * s
            pos = ((2 * s3 - 3 * s2 + 1) * k0.pos_rad + (s3 - 2 * s2 + s) * T * k0.vel_rad_s
                   + (-2 * s3 + 3 * s2) * k1.pos_rad + (s3 - s2) * T * k1.vel_rad_s)
            out.append((pos, k0.vel_rad_s + s * (k1.vel_rad_s - k0.vel_rad_s), k0.tau_nm + s * (k1.tau_nm - k0.tau_nm)))
        return out

    def _operate(self, q: float, qd: float) -> float:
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
        if not self.p.pos_min_rad <= q_next <= self.p.pos_max_rad:  # the demand stops at a limit
            q_next, v = min(max(q_next, self.p.pos_min_rad), self.p.pos_max_rad), 0.0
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


class DriveStation:
    """The drives' side of the bus: one network, six drives, and the frame check in front of them.

    A received frame whose COB-ID no drive listens to is counted (0x2031) on every drive; one
    of the wrong length for its service (SYNC 0/1, NMT 2, SDO 8 bytes, an RPDO its mapped
    length) is counted (0x2030) on the drives it addresses; both are ignored.
    """

    def __init__(self, link, node_ids, dt_s: float, q0_rad, clock, ods=None):
        from .bus import SyncNetwork

        self.network = SyncNetwork(link, "drives")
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
        """(drives addressed, allowed lengths) for a COB-ID, or None if no drive listens to it."""
        if can_id == SYNC_COB_ID:
            return self.drives, (0, 1)
        if can_id == NMT_COB_ID:
            return self.drives, (2,)
        node = can_id - 0x600
        if node in self.by_id:
            return [self.by_id[node]], (8,)
        for d in self.drives:
            n = d.rpdo_lengths.get(can_id)
            if n is not None:
                return [d], (n,)
        return None

    def on_frame(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        owners = self._routes.get(cid, False)
        if owners is False:
            owners = self._routes[cid] = self._owners(cid)
        if cid == NMT_COB_ID:  # the drives reload their PDO maps on NMT commands
            self._routes = {}
        self._deliver(msg, owners)

    def _deliver(self, msg: can.Message, owners) -> None:
        if owners is None or msg.is_remote_frame:
            for d in self.drives:
                d.counters.unknown_cob_id += 1
            return
        drives, lengths = owners
        if len(msg.data) not in lengths:
            for d in drives:
                d.counters.malformed += 1
            return
        try:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        except (struct.error, ValueError, KeyError, IndexError) as exc:  # a payload no object accepts
            for d in drives:
                d.counters.malformed += 1
                d._event(f"frame 0x{msg.arbitration_id:03X} ignored: {exc}")

    def step(self, q, qd) -> np.ndarray:
        """One 400 us loop of every drive: torques (n,) N m."""
        return np.array([d.step(a, b) for d, a, b in zip(self.drives, q.tolist(), qd.tolist())])

    def events(self) -> list[DriveEvent]:
        return sorted((e for d in self.drives for e in d.events), key=lambda e: (e.t_s, e.node_id))
