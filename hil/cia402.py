"""The drive side of the CiA 402 state machine (canopen only has the master side).

``StateMachine.command(controlword)`` applies the transitions of CiA 402 (numbers in the
comments); ``fault()``, ``quick_stop_done()`` and ``fault_reaction_done()`` are the drive's own
events. ``statusword`` encodes the state (bits 0-6) plus "voltage enabled" (4), "warning" (7),
"remote" (9), "target reached" (10), "internal limit active" (11) and the operation-mode-specific
bits of the cyclic modes: 12 "drive follows the command value", 13 "following error" (CiA 402-2,
6041h and the csp/csv/cst statusword tables). The drive sets the flags (``StateMachine.flags``).
"""
from __future__ import annotations

from dataclasses import dataclass

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

STATE_BITS = {NOT_READY: 0x00, SWITCH_ON_DISABLED: 0x40, READY_TO_SWITCH_ON: 0x21, SWITCHED_ON: 0x23,
              OPERATION_ENABLED: 0x27, QUICK_STOP_ACTIVE: 0x07, FAULT_REACTION_ACTIVE: 0x0F, FAULT: 0x08}
VOLTAGE_ENABLED, WARNING, REMOTE, TARGET_REACHED, INTERNAL_LIMIT = 0x10, 0x80, 0x200, 0x400, 0x800
DRIVE_FOLLOWS, FOLLOWING_ERROR = 0x1000, 0x2000  # bits 12 and 13 in csp (csv and cst: bit 12 only)
FAULT_RESET_BIT = 0x80
ENERGISED = (OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE)

MODE_CSP, MODE_CSV, MODE_CST = 8, 9, 10
MODE_PP, MODE_PV, MODE_HM = 1, 3, 6
SUPPORTED_MODES = (MODE_PP, MODE_PV, MODE_HM, MODE_CSP, MODE_CSV, MODE_CST)  # 6502h = 0x3A5
QUICK_STOP_OPTIONS = (0, 1, 2, 5, 6)  # 605Ah: 3, 4 (current / voltage limit) are not emulated
FAULT_REACTION_OPTIONS = (0, 1, 2)    # 605Eh: disable drive, slow-down ramp, quick-stop ramp
# 6007h abort connection option code (the reaction to a lost heartbeat)
ABORT_NONE, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3


# the state bits of a statusword: (mask, value) per state, as CiA 402 tabulates them
STATE_MASKS = {NOT_READY: (0x4F, 0x00), SWITCH_ON_DISABLED: (0x4F, 0x40), READY_TO_SWITCH_ON: (0x6F, 0x21),
               SWITCHED_ON: (0x6F, 0x23), OPERATION_ENABLED: (0x6F, 0x27), QUICK_STOP_ACTIVE: (0x6F, 0x07),
               FAULT_REACTION_ACTIVE: (0x4F, 0x0F), FAULT: (0x4F, 0x08)}


def decode_statusword(sw: int) -> str | None:
    """The state a statusword shows (its bits 0-3, 5 and 6), or None for a pattern of no state."""
    return next((state for state, (mask, value) in STATE_MASKS.items() if int(sw) & mask == value), None)


def decode_command(cw: int) -> str | None:
    """The device-control command of a controlword (bit 7 aside), or None for a reserved pattern."""
    if (cw & 0x02) == 0:
        return "disable voltage"
    if (cw & 0x06) == 0x02:
        return "quick stop"
    if (cw & 0x07) == 0x06:
        return "shutdown"
    if (cw & 0x0F) == 0x07:
        return "switch on"
    if (cw & 0x0F) == 0x0F:
        return "enable operation"
    return None


# the controlword's transitions (CiA 402's state machine): state -> {command: next state}; 13-15
# (faults) are ``fault``, ``fault_reaction_done`` and the fault reset, 16 depends on 0x605A
TRANSITIONS = {
    SWITCH_ON_DISABLED: {"shutdown": READY_TO_SWITCH_ON},  # 2
    READY_TO_SWITCH_ON: {"switch on": SWITCHED_ON, "enable operation": OPERATION_ENABLED,  # 3, 3 + 4
                         "disable voltage": SWITCH_ON_DISABLED, "quick stop": SWITCH_ON_DISABLED},  # 7
    SWITCHED_ON: {"enable operation": OPERATION_ENABLED, "shutdown": READY_TO_SWITCH_ON,  # 4, 6
                  "disable voltage": SWITCH_ON_DISABLED, "quick stop": SWITCH_ON_DISABLED},  # 10
    OPERATION_ENABLED: {"switch on": SWITCHED_ON, "shutdown": READY_TO_SWITCH_ON,  # 5, 8
                        "disable voltage": SWITCH_ON_DISABLED, "quick stop": QUICK_STOP_ACTIVE},  # 9, 11
    QUICK_STOP_ACTIVE: {"disable voltage": SWITCH_ON_DISABLED},  # 12
}


@dataclass
class StateMachine:
    """The drive's CiA 402 state; ``quick_stop_option`` is 0x605A (0-2: end in SWITCH ON DISABLED,
    5-6: stay in QUICK STOP ACTIVE)."""

    state: str = SWITCH_ON_DISABLED  # transitions 0 and 1 happen at power-up
    last_controlword: int = 0
    quick_stop_option: int = 2
    flags: int = 0

    @property
    def statusword(self) -> int:
        sw = STATE_BITS[self.state] | REMOTE | self.flags
        if self.state in (READY_TO_SWITCH_ON, SWITCHED_ON) + ENERGISED:
            sw |= VOLTAGE_ENABLED
        return sw

    def command(self, cw: int) -> str:
        """Apply a controlword; return the new state."""
        rising_reset = bool(cw & FAULT_RESET_BIT) and not (self.last_controlword & FAULT_RESET_BIT)
        self.last_controlword = cw
        s, cmd = self.state, decode_command(cw)
        if s == FAULT:
            if rising_reset:
                self.state = SWITCH_ON_DISABLED  # 15
            return self.state
        if s == FAULT_REACTION_ACTIVE or cw & FAULT_RESET_BIT:
            return self.state
        if s == QUICK_STOP_ACTIVE and cmd == "enable operation" and self.quick_stop_option >= 5:
            self.state = OPERATION_ENABLED  # 16
        else:
            self.state = TRANSITIONS.get(s, {}).get(cmd, s)
        return self.state

    def fault(self) -> None:
        """A fault was detected: transition 13 (from any state but FAULT)."""
        if self.state != FAULT:
            self.state = FAULT_REACTION_ACTIVE

    def fault_reaction_done(self) -> None:
        if self.state == FAULT_REACTION_ACTIVE:
            self.state = FAULT  # 14

    def quick_stop_done(self) -> None:
        """The quick-stop ramp reached standstill: transition 12 for options 0-4."""
        if self.state == QUICK_STOP_ACTIVE and self.quick_stop_option < 5:
            self.state = SWITCH_ON_DISABLED
