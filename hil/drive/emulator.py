"""The CiA 402 drive emulator: one per axis, on the drive station's side of the bus.

Each drive is a ``node.DriveNode`` (canopen's ``LocalNode``) built from the shipped EDS
(``hil/drive402.eds``): that gives the SDO server, NMT slave, heartbeat producer (0x1017) and
EMCY producer. ``DriveEmulator`` adds, one job a module:

- here: the CiA 402 state machine of ``hil.cia402`` (controlword 0x6040 by SDO or RPDO1,
  statusword 0x6041 in the event-driven TPDO1), the modes (0x6060/0x6061) and the internal loop,
  every 400 us: ``waiter_env.control.CascadedPD`` (position P -> velocity PI, gains
  0x2010-0x2014 written by SDO, ``AxisLoop``) plus the torque offset, limited to 0x6072;
  ``engage_holding_brake``: commissioning starts the axis loop before any master enables the
  drive, so the brake holds the arm from power-up;
- ``dictionary``: the object dictionary hooks, the PDOs, the heartbeat consumer;
- ``interpolation``: CSP, CSV and CST between the SYNC-latched setpoints;
- ``reactions``: faults, EMCY, the quick stop and fault reaction ramps, the holding brake;
- ``profiles``: PP, PV and HM, a trajectory generator on the same loop, no SYNC watchdog; a mode
  switch while moving starts the new mode from the present demand; the position values (0x6064,
  0x607A, 0x607D) are taken from the home position once homed.
"""
from __future__ import annotations

from dataclasses import dataclass

import canopen
import numpy as np

from waiter_env.control import CascadedPDGains, ControlError

from .. import cia402
from ..units import EDS_PATH, EMCY_NO_ERROR, EMCY_PARAMETER, ERR_REG_GENERIC, POSITION_UNIT_RAD
from . import profiles
from .dictionary import SYNC_COB_ID, DriveDictionary, DriveParams
from .interpolation import Interpolation, Knot
from .node import NMT_RESET_COMMUNICATION, NMT_RESET_NODE, DriveNode
from .reactions import FaultReactions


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


class DriveEmulator(DriveDictionary, Interpolation, FaultReactions):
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
        self.p = DriveParams()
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
        self._k0, self._k1 = Knot(q0_rad), Knot(q0_rad)
        self._table = None
        self._pending: Knot | None = None  # a knot that came early, waiting for its segment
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
        self._event_tpdos: list = []  # dictionary.EventTpdo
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
        self._k1 = Knot(self.q_rad, 0.0, tau0)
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
        demand, position and velocity (``profiles``)."""
        if self.mode in profiles.PROFILE_MODES:
            pos, vel = self.profile.pos_rad, self.profile.vel_rad_s
        else:
            pos, vel, _ = self._demand_at(self._phase_steps)
        if mode in profiles.PROFILE_MODES:
            self.profile.start(mode, pos, vel, self.sm.last_controlword)
            return
        self._k1 = self._k0 = Knot(pos, vel, self._hold_tau_nm)  # continues at vel until the next knot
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

    def _event(self, what: str, code: int = 0) -> None:
        self.events.append(DriveEvent(self.clock(), self.id, what, code))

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

    # --- readouts ----------------------------------------------------------------------------
    def status(self) -> dict:
        return {"node_id": self.id, "state": self.sm.state, "statusword": f"0x{self.sm.statusword:04X}",
                "error_code": f"0x{self.error_code:04X}", "nmt": self.node.nmt.state, **self.counters.as_dict()}
