"""CiA 402's profile modes on the drive emulator's 400 us loop: profile position (1), profile
velocity (3) and homing (6), as canopen's ``profiles/p402.py`` drives them from the master side.

``ProfileMotion`` is the drive's trajectory generator in these modes: each loop step it moves a
demand (position, velocity) that the axis loop follows, and it gives the statusword bits that
belong to the mode. Ramps are trapezoids: the velocity moves towards its goal at most at the
profile acceleration 0x6083 (speeding up) or deceleration 0x6084 (slowing down), never above the
profile velocity 0x6081 nor the axis's maximum 0x607F, and a move stops where the brake curve
v = sqrt(2 a_dec d) meets its target, so it takes the trapezoid's (or triangle's) time.

- **PP.** Controlword bit 4 (rising): a new set-point 0x607A, relative to the last target with
  bit 6; with bit 5 it replaces the move in progress at once, without it waits for the move's end
  (one set-point buffered). Statusword bit 12 acknowledges a set-point until bit 4 falls, bit 10
  is target reached (the demand at the target and the axis within 0x6067), dropped while a move
  runs. A target outside the software position limits 0x607D is clamped to them (CiA 402's
  position limit function) with statusword bit 11 and EMCY 0x8612 (reference limit).
- **PV.** 0x60FF target velocity, ramped; bit 10 when the actual velocity is within 0x606D of it,
  bit 12 when the axis is at rest. The ramp stops at the software position limits.
- **HM.** Methods 35 and 37 (the current position is the home position), 33 and 34 (the next
  index pulse in the negative / positive direction at 0x6099:2, with 0x609A; the encoder's index
  comes every 0x2040 of joint angle). At home the position actual value becomes the home offset
  0x607C. Bit 4 rising starts homing, falling interrupts it; bit 12 homing attained, bit 10
  target reached (or interrupted), bit 13 homing error (no index within two pitches, or a limit).
- **Halt** (controlword bit 8) stops any of them at 0x6084; clearing it resumes the motion.
- **Mode switches while moving** are bumpless: the new mode starts from the present demand
  (position and velocity). Into PP or HM the axis decelerates at 0x6084 and holds until a
  set-point or bit 4 comes; into PV it ramps to 0x60FF; into CSP the interpolation continues from
  the demand (``DriveEmulator``).

Positions here are the axis's (rad, as the plant's joint); ``PositionFrame`` turns them into the
drive's position values (0x6064, 0x607A) once homing set a home.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

MODE_PP, MODE_PV, MODE_HM = 1, 3, 6
PROFILE_MODES = (MODE_PP, MODE_PV, MODE_HM)
HOMING_METHODS = (33, 34, 35, 37)  # index pulse negative / positive, current position (35 and its CiA 402-2 alias 37)
NEW_SETPOINT, CHANGE_IMMEDIATELY, RELATIVE, HALT = 0x10, 0x20, 0x40, 0x100
TARGET_REACHED, INTERNAL_LIMIT, ACK, ERROR_BIT = 0x400, 0x800, 0x1000, 0x2000
EMCY_REFERENCE_LIMIT = 0x8612  # CiA 402: positioning controller, "reference limit"
INDEX_SEARCH_PITCHES = 2.0     # no index pulse within this many pitches: homing error


@dataclass
class ProfileParams:
    """The profile objects the generator uses, in SI units (updated on every SDO write)."""

    velocity_rad_s: float = 0.1         # 0x6081 profile velocity
    accel_rad_s2: float = 1.0           # 0x6083 profile acceleration
    decel_rad_s2: float = 5.0           # 0x6084 profile deceleration
    max_velocity_rad_s: float = math.inf  # 0x607F max profile velocity
    velocity_window_rad_s: float = 0.01  # 0x606D
    home_offset_rad: float = 0.0        # 0x607C
    method: int = 37                    # 0x6098
    switch_speed_rad_s: float = 0.05    # 0x6099:1 (search for switch; unused by the index methods)
    zero_speed_rad_s: float = 0.02      # 0x6099:2 (search for zero: the index pulse)
    homing_accel_rad_s2: float = 1.0    # 0x609A
    index_pitch_rad: float = 2 * math.pi / 100  # 0x2040: one motor revolution through a 100:1 gear

    # (index, sub-index) -> (field, unit)
    OBJECTS = {(0x6081, 0): ("velocity_rad_s", 1e-6), (0x6083, 0): ("accel_rad_s2", 1e-6),
               (0x6084, 0): ("decel_rad_s2", 1e-6), (0x607F, 0): ("max_velocity_rad_s", 1e-6),
               (0x606D, 0): ("velocity_window_rad_s", 1e-6), (0x607C, 0): ("home_offset_rad", 1e-6),
               (0x6098, 0): ("method", None), (0x6099, 1): ("switch_speed_rad_s", 1e-6),
               (0x6099, 2): ("zero_speed_rad_s", 1e-6), (0x609A, 0): ("homing_accel_rad_s2", 1e-6),
               (0x2040, 0): ("index_pitch_rad", 1e-6)}

    def update(self, index: int, subindex: int, value) -> bool:
        """Take a written value; whether it was one of these objects."""
        entry = self.OBJECTS.get((index, subindex))
        if entry is None:
            return False
        name, unit = entry
        setattr(self, name, int(value) if unit is None else float(value) * unit)
        return True


@dataclass
class PositionFrame:
    """The drive's position values against the axis: value = q - home + offset once homed (the
    home offset 0x607C is where the home position reads, CiA 402); before homing value = q. The
    software position limits 0x607D are relative to the home position."""

    home_rad: float = 0.0
    offset_rad: float = 0.0

    def value(self, q_rad: float) -> float:
        return q_rad - self.home_rad + self.offset_rad

    def axis(self, value_rad: float) -> float:
        return value_rad - self.offset_rad + self.home_rad

    def limits(self, lo_rad: float, hi_rad: float) -> tuple[float, float]:
        """0x607D's limits as axis positions."""
        return lo_rad + self.home_rad, hi_rad + self.home_rad


def ramp_velocity(v: float, goal: float, accel: float, decel: float, dt: float) -> float:
    """One step of v towards goal: at most accel while speeding up, decel while slowing down."""
    if v * goal < 0.0 or abs(goal) < abs(v):  # slowing down (through zero if it reverses)
        step = decel * dt
    else:
        step = accel * dt
    if abs(goal - v) <= step:
        return goal
    return v + math.copysign(step, goal - v)


class ProfileMotion:
    """The PP / PV / HM generator of one drive (module docstring). ``limits`` returns the
    software position limits (axis rad); ``event(text, code)`` records and sends an EMCY."""

    def __init__(self, params: ProfileParams, frame: PositionFrame, dt_s: float, limits, event):
        self.p, self.frame, self.dt_s = params, frame, dt_s
        self._limits, self._event = limits, event
        self.mode = MODE_PP
        self.pos_rad = self.vel_rad_s = 0.0
        self.target_rad: float | None = None    # the PP move's target (axis), None: hold
        self._buffered: float | None = None
        self.ack = self.limited = self.error = self.attained = self.halted = False
        self._homing = False
        self._index_at_rad: float | None = None
        self._search_from_rad = 0.0
        self._cw = 0
        self.target_velocity_rad_s = 0.0  # 0x60FF (the drive sets it on every write)

    # --- entering a mode, controlword ---------------------------------------------------------
    def start(self, mode: int, pos_rad: float, vel_rad_s: float, cw: int) -> None:
        """Enter ``mode`` (a switch, or enabling) from the present demand."""
        self.mode, self.pos_rad, self.vel_rad_s = mode, pos_rad, vel_rad_s
        self.target_rad = self._buffered = None
        self.ack = self.limited = self.error = False
        self.attained = self._homing = False
        self._index_at_rad = None
        self._cw = cw & ~NEW_SETPOINT  # a bit 4 already set is not a new set-point
        self.halted = bool(cw & HALT)

    def controlword(self, cw: int, setpoint_rad: float) -> None:
        """A controlword in OPERATION ENABLED; ``setpoint_rad`` is 0x607A as a drive value."""
        rising, falling = cw & ~self._cw, self._cw & ~cw
        self._cw = cw
        self.halted = bool(cw & HALT)
        if self.mode == MODE_PP:
            if rising & NEW_SETPOINT:
                self._new_setpoint(setpoint_rad, cw)
            if falling & NEW_SETPOINT:
                self.ack = self._buffered is not None  # the handshake; a buffered one stays acknowledged
        elif self.mode == MODE_HM:
            if rising & NEW_SETPOINT:
                self._start_homing()
            elif falling & NEW_SETPOINT and self._homing:
                self._homing = False  # interrupted: decelerate and hold, neither attained nor an error

    def _new_setpoint(self, setpoint: float, cw: int) -> None:
        base = self.target_rad if self.target_rad is not None else self.pos_rad
        target = self.frame.axis(setpoint) if not cw & RELATIVE else base + setpoint
        lo, hi = self._limits()
        if not lo <= target <= hi:
            self.limited = True
            self._event(f"target {self.frame.value(target):+.6f} rad outside 0x607D: clamped to the limit",
                        EMCY_REFERENCE_LIMIT)
            target = min(max(target, lo), hi)
        else:
            self.limited = False
        if cw & CHANGE_IMMEDIATELY or self.target_rad is None or self._done():
            self.target_rad, self._buffered = target, None
        elif self._buffered is None:
            self._buffered = target
        else:
            return  # the buffer is full: not acknowledged
        self.ack = True

    def _start_homing(self) -> None:
        self.attained = self.error = False
        if self.p.method in (35, 37):
            self._set_home(self.pos_rad)
            return
        self._homing = True
        self._index_at_rad = None
        self._search_from_rad = self.pos_rad

    def _set_home(self, at_rad: float) -> None:
        """The home position is ``at_rad`` (axis): its position value becomes the home offset."""
        self.frame.home_rad, self.frame.offset_rad = at_rad, self.p.home_offset_rad
        self.attained, self._homing = True, False

    # --- the loop -----------------------------------------------------------------------------
    def step(self, q_rad: float) -> tuple[float, float]:
        """One loop step: the demand (position rad, velocity rad/s) of the axis."""
        goal = self._goal_velocity()
        accel = self.p.homing_accel_rad_s2 if self.mode == MODE_HM else self.p.accel_rad_s2
        decel = self.p.homing_accel_rad_s2 if self.mode == MODE_HM else self.p.decel_rad_s2
        dt = self.dt_s
        v0, pos0 = self.vel_rad_s, self.pos_rad
        v = ramp_velocity(v0, goal, accel, decel, dt)
        pos = pos0 + 0.5 * (v0 + v) * dt
        if self.mode == MODE_PP and self.target_rad is not None and not self.halted:
            pos, v = self._arrive(pos0, pos, v)
        lo, hi = self._limits()
        if not lo <= pos <= hi:  # the demand never leaves the software limits
            pos, v = min(max(pos, lo), hi), 0.0
            if self._homing:
                self._homing_error("a software position limit reached before the index pulse")
        self.pos_rad, self.vel_rad_s = pos, v
        if self._homing:
            self._search_index(q_rad)
        return pos, v

    def _goal_velocity(self) -> float:
        if self.halted:
            return 0.0
        if self.mode == MODE_PP:
            if self.target_rad is None:
                return 0.0
            d = self.target_rad - self.pos_rad
            return math.copysign(min(self._clip(self.p.velocity_rad_s), self._brake_speed(d, self.p.decel_rad_s2)), d)
        if self.mode == MODE_PV:
            goal, decel = self._clip(self.target_velocity_rad_s), self.p.decel_rad_s2
        elif self._homing:
            goal = self._clip(self.p.zero_speed_rad_s if self.p.method == 34 else -self.p.zero_speed_rad_s)
            decel = self.p.homing_accel_rad_s2
        else:
            return 0.0
        lo, hi = self._limits()  # PV and the index search stop at the software limits
        room = hi - self.pos_rad if goal > 0 else self.pos_rad - lo
        return math.copysign(min(abs(goal), self._brake_speed(math.copysign(max(room, 0.0), goal), decel)), goal)

    def _brake_speed(self, d: float, a: float) -> float:
        """The fastest speed that still stops within ``d`` (signed, from the demand): the brake curve
        v = sqrt(2 a d) at the end of this step (d shrinks by the step's mean speed). Following it,
        each step slows by exactly a dt and the motion stops on the spot."""
        dt = self.dt_s
        ahead = max(abs(d) - 0.5 * math.copysign(1.0, d) * self.vel_rad_s * dt, 0.0)
        return a * (math.sqrt(0.25 * dt * dt + 2.0 * ahead / a) - 0.5 * dt)

    def _arrive(self, pos0: float, pos: float, v: float) -> tuple[float, float]:
        """PP: a step that reaches or passes the target at a crawl (the brake curve's last steps,
        within 4 a_dec dt) ends the move there; a buffered set-point starts. One that passes it
        faster (a new target inside the stopping distance) goes on, and comes back."""
        t = self.target_rad
        if (t - pos0) * (t - pos) <= 0.0 and abs(v) <= 4.0 * self.p.decel_rad_s2 * self.dt_s:
            pos, v = t, 0.0
            if self._buffered is not None:
                self.target_rad, self._buffered = self._buffered, None
                self.ack = bool(self._cw & NEW_SETPOINT)
        return pos, v

    def _clip(self, v: float) -> float:
        return max(-self.p.max_velocity_rad_s, min(self.p.max_velocity_rad_s, v))

    def _search_index(self, q_rad: float) -> None:
        """Index methods: the first index pulse the axis passes in the search direction is home;
        the axis then stops (its demand decelerates) and holds."""
        pitch = self.p.index_pitch_rad
        if self._index_at_rad is None:
            k = math.floor(q_rad / pitch) if self.p.method == 34 else math.ceil(q_rad / pitch)
            start = math.floor(self._search_from_rad / pitch) if self.p.method == 34 else \
                math.ceil(self._search_from_rad / pitch)
            if k != start:
                self._index_at_rad = k * pitch
                self._set_home(self._index_at_rad)
                self._homing = False
                return
        if abs(q_rad - self._search_from_rad) > INDEX_SEARCH_PITCHES * pitch:
            self._homing_error("no index pulse found")

    def _homing_error(self, why: str) -> None:
        self._homing, self.error = False, True
        self._event(f"homing error: {why}", 0)

    def _done(self) -> bool:
        return self.target_rad is None or (self.pos_rad == self.target_rad and self.vel_rad_s == 0.0)

    # --- the statusword -----------------------------------------------------------------------
    def status_bits(self, q_rad: float, qd_rad_s: float, position_window_rad: float) -> int:
        """Bits 10-13 of the statusword in this mode."""
        bits = INTERNAL_LIMIT if self.limited else 0
        at_rest = self.vel_rad_s == 0.0
        if self.mode == MODE_PP:
            if self.ack:
                bits |= ACK
            if self.target_rad is not None:
                if self._done() and self._buffered is None and abs(q_rad - self.target_rad) <= position_window_rad:
                    bits |= TARGET_REACHED
            elif self.halted and at_rest:
                bits |= TARGET_REACHED
        elif self.mode == MODE_PV:
            goal = 0.0 if self.halted else self._clip(self.target_velocity_rad_s)
            if abs(qd_rad_s - goal) <= self.p.velocity_window_rad_s and self.vel_rad_s == goal:
                bits |= TARGET_REACHED
            if abs(qd_rad_s) <= self.p.velocity_window_rad_s:
                bits |= ACK  # pv: "speed = 0"
        else:
            if self.attained:
                bits |= ACK
            if self.error:
                bits |= ERROR_BIT
            if not self._homing and at_rest and (self.attained or self.error or self._interrupted()):
                bits |= TARGET_REACHED
        return bits

    def _interrupted(self) -> bool:
        return not self._cw & NEW_SETPOINT and not self.attained
