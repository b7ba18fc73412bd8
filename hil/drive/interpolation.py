"""The cyclic synchronous modes' interpolation (CSP, CSV, CST) of the drive emulator.

The synchronous RPDOs (target position 0x607A with velocity offset 0x60B1, torque offset 0x60B2)
are latched at SYNC as the setpoint for one bus cycle later; between two setpoints the 400 us
loop interpolates the position with a cubic Hermite (knot slopes: the velocity offsets), the
velocity and torque offsets linearly; without 0x60B1 mapped, the position is interpolated
linearly (CiA 402's sub-mode 0 of 0x60C0). A target outside the software position limits 0x607D
is refused (as a missing setpoint: the demand never jumps to the limit).

Transport jitter, as real drives tolerate it: a SYNC that comes early (after its setpoints, as
from a master or bridge that sent a burst of cycles) or late starts the next interpolation
segment where the demand is at that moment, never jumping back to the last knot. A SYNC within a
quarter of 0x1006 of the last with no setpoint between them is a duplicate (EMCY 0x8700, ignored).

A mix-in of ``emulator.DriveEmulator``: it works on the emulator's state.
"""
from __future__ import annotations

from dataclasses import dataclass

from .. import cia402
from ..units import EMCY_SYNC, ERR_REG_COMMUNICATION, POSITION_UNIT_RAD, VELOCITY_UNIT_RAD_S
from . import profiles

EARLY_SYNC_FRACTION = 0.25  # a SYNC sooner than this part of 0x1006 after the last is ignored (EMCY 0x8700)


@dataclass
class Knot:
    """An interpolation knot: the demand (position, velocity, torque offset) at a SYNC."""

    pos_rad: float = 0.0
    vel_rad_s: float = 0.0
    tau_nm: float = 0.0


class Interpolation:
    """SYNC, the latch of the setpoints and the demand between two knots, of ``DriveEmulator``
    (a mix-in)."""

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
        knot = Knot(pos, vel, tau)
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

    def _reference(self) -> tuple[float, float, float]:
        """The demand (position, velocity, torque) of this loop step between the two knots."""
        i = self._phase_steps
        if i == self._steps_per_cycle and self._pending is not None:  # the segment's end: the waiting knot
            self._start_segment(self._pending, resync=False)
            self._pending = None
            i = 0
        self._phase_steps = i + 1
        return self._demand_at(i)

    def _start_segment(self, knot: Knot, resync: bool) -> None:
        """The next interpolation segment, towards ``knot``, from the last knot or (``resync``)
        from the demand at this moment."""
        if resync:
            self._k0 = Knot(*self._demand_at(self._phase_steps))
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
