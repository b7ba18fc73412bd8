"""The drive emulator's faults and their reactions, the ramps and the holding brake.

- faults: a following error beyond 0x6065 for longer than 0x6066 (EMCY 0x8611), SYNC or the
  cyclic RPDOs missing for 0x2020 cycles (EMCY 0x8250, reaction 0x2021: quick stop or fault), an
  injected hardware fault (EMCY 0x5000), a lost heartbeat of a node in 0x1016 (EMCY 0x8130,
  reaction 0x6007), a CSP target beyond 0x607D (statusword bit 11, EMCY 0x8612);
- the fault reaction (0x605E) and the quick stop (0x605A) ramp the speed down at 0x6084 or 0x6085;
- the holding brake: whenever the drive is not energised (and after a ramp reached standstill)
  the brake holds the axis where it engaged. The plant has no brake, so the emulator applies the
  brake's torque: a stiff hold about the engage position on top of the last torque offset.

A mix-in of ``emulator.DriveEmulator``: it works on the emulator's state.
"""
from __future__ import annotations

import numpy as np

from .. import cia402
from ..units import (EMCY_DRIVE_HARDWARE, EMCY_FOLLOWING_ERROR, EMCY_HEARTBEAT, EMCY_NO_ERROR, EMCY_RPDO_TIMEOUT,
                     ERR_REG_COMMUNICATION, ERR_REG_GENERIC, ERR_REG_PROFILE)
from . import profiles
from .node import SDO_STATES


class FaultReactions:
    """Faults, EMCY, the quick stop and fault reaction ramps and the brake of ``DriveEmulator``
    (a mix-in)."""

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

    # --- ramps and the brake ----------------------------------------------------------------
    def _stopping(self, q: float, qd: float) -> float:
        """The torque once a communication loss stopped the drive (ramp, or the brake)."""
        state = self.sm.state
        if state in (cia402.QUICK_STOP_ACTIVE, cia402.FAULT_REACTION_ACTIVE) and np.isfinite(self._ramp_v):
            return self._ramp(q, qd)
        return self._brake(q, qd)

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
