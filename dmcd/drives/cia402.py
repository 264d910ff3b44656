"""The CiA 402 power state machine, pure: statusword decoding, the master's next
controlword, and the drive's reaction to one.

Both sides live here so that the master (``next_controlword``) and the simulated drive
(``drive_transition``, ``statusword``) are tested against each other. Nothing here blocks,
sleeps or does I/O: each call is one step, cheap enough for every cycle.

Transition numbers follow CiA 402 (IEC 61800-7-201): 1 automatic after boot, 2 shutdown,
3 switch on, 4 enable operation, 5 disable operation, 6 and 8 shutdown, 7, 9 and 10 disable
voltage or quick stop, 11 quick stop, 12 quick stop completed or disable voltage, 13 a
fault (raised by the drive, not by a controlword), 14 fault reaction completed, 15 fault
reset, 16 enable operation out of quick stop.
"""

from __future__ import annotations

import enum


class State(enum.IntEnum):
    """A CiA 402 power state, or ``UNKNOWN`` for a statusword that matches none."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7
    UNKNOWN = 8


# Controlword commands (0x6040). Bit 7 fault reset acts on its rising edge only.
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080

# Statusword (0x6041) bits that are set independently of the state.
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800

# (mask, value) of each state's statusword, per the CiA 402 table.
_STATE_BITS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}
_BY_4F = {v: s for s, (m, v) in _STATE_BITS.items() if m == 0x4F}
_BY_6F = {v: s for s, (m, v) in _STATE_BITS.items() if m == 0x6F}
_VOLTAGE_STATES = frozenset({State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE})
_TARGETS = frozenset(
    {
        State.SWITCH_ON_DISABLED,
        State.READY_TO_SWITCH_ON,
        State.SWITCHED_ON,
        State.OPERATION_ENABLED,
        State.QUICK_STOP_ACTIVE,
    }
)

# States the master waits out with 0x0000: the drive leaves them by itself (or, for an
# unknown statusword, disable voltage is the one command that is safe from any state).
_WAIT_STATES = frozenset({State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE, State.UNKNOWN})

# The word that holds (or, one step away, reaches) each target from switched on or
# operation enabled: transitions 4, 5, 6, 8.
_HOLD: dict[State, int] = {
    State.READY_TO_SWITCH_ON: CW_SHUTDOWN,
    State.SWITCHED_ON: CW_SWITCH_ON,
    State.OPERATION_ENABLED: CW_ENABLE_OPERATION,
}


def decode(statusword: int) -> State:
    """The state a statusword reports, by the masks 0x4F / 0x6F (never by exact value).

    Warning, remote, target reached and the other independent bits are ignored; a word
    that matches no state (e.g. 0x0001) is ``UNKNOWN``. Never raises for an int.
    """
    state = _BY_4F.get(statusword & 0x4F)
    if state is not None:
        return state
    return _BY_6F.get(statusword & 0x6F, State.UNKNOWN)


def statusword(state: State, extra: int = 0) -> int:
    """The canonical statusword of ``state`` for a simulated drive, OR ``extra``.

    State bits per the table, bit 4 (voltage enabled) in switched on, operation enabled and
    quick stop active, bit 9 (remote) always. ``extra`` (e.g. ``SW_TARGET_REACHED``,
    ``SW_WARNING``) must be a 16-bit word that leaves the state's mask alone, so that
    ``decode(statusword(s, extra)) == s``; ``ValueError`` otherwise, and for ``UNKNOWN``.
    """
    bits = _STATE_BITS.get(state)
    if bits is None:
        raise ValueError(f"state must be a CiA 402 state, not {state!r}")
    mask, value = bits
    if not 0 <= extra <= 0xFFFF or extra & mask:
        raise ValueError(
            f"extra must be a 16-bit word outside the {state.name} mask 0x{mask:02X},"
            f" got 0x{extra:X}"
        )
    if state in _VOLTAGE_STATES:
        value |= SW_VOLTAGE_ENABLED
    return value | SW_REMOTE | extra


def next_controlword(state: State, target: State, last_controlword: int) -> int:
    """The master's next controlword to move a drive from ``state`` towards ``target``.

    One transition per call: call it every cycle with the freshly decoded state and the
    word sent last, until the state is the target (then it returns the word that holds
    it). ``target`` is one of switch on disabled, ready to switch on, switched on,
    operation enabled or quick stop active (``ValueError`` otherwise).

    - Fault: the drive resets on the 0→1 edge of bit 7, so the word alternates
      ``CW_FAULT_RESET`` and 0x0000 (0x80 if the last word had bit 7 clear, else 0x00):
      a fresh edge every second call, for whatever target.
    - Fault reaction active, not ready to switch on, or an unknown state: 0x0000 (disable
      voltage), and wait for the drive's automatic transition.
    - Quick stop active towards operation enabled: enable operation (transition 16, which
      CiA 402 allows when the quick stop option permits); towards anything else disable
      voltage first (transition 12).
    - A quick stop never energises a drive: towards quick stop active the word is
      ``CW_QUICK_STOP`` (outside the cases above), which ends in switch on disabled from
      any state but operation enabled.

    The words are bare commands; a master that uses halt (bit 8) or mode bits ORs them in.
    """
    if target not in _TARGETS:
        raise ValueError(
            f"target must be one of {', '.join(s.name for s in sorted(_TARGETS))}, not {target!r}"
        )
    if state is State.FAULT:
        return CW_DISABLE_VOLTAGE if last_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    if state in _WAIT_STATES:
        return CW_DISABLE_VOLTAGE
    if target is State.QUICK_STOP_ACTIVE:
        return CW_QUICK_STOP
    if state is State.QUICK_STOP_ACTIVE:
        return CW_ENABLE_OPERATION if target is State.OPERATION_ENABLED else CW_DISABLE_VOLTAGE
    if target is State.SWITCH_ON_DISABLED:
        return CW_DISABLE_VOLTAGE
    if state is State.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state is State.READY_TO_SWITCH_ON:
        return CW_SHUTDOWN if target is State.READY_TO_SWITCH_ON else CW_SWITCH_ON
    return _HOLD[target]  # switched on or operation enabled


class _Command(enum.Enum):
    """The device command a controlword carries (bit 7 clear), per the CiA 402 masks."""

    SHUTDOWN = enum.auto()  # 0xxx x110, mask 0x87
    SWITCH_ON = enum.auto()  # 0xxx 0111, mask 0x8F (also "disable operation")
    ENABLE_OPERATION = enum.auto()  # 0xxx 1111, mask 0x8F
    DISABLE_VOLTAGE = enum.auto()  # 0xxx xx0x, mask 0x82
    QUICK_STOP = enum.auto()  # 0xxx x01x, mask 0x86
    NONE = enum.auto()  # bit 7 set: no command (a fault reset acts on its edge)


def _command(controlword: int) -> _Command:
    """Classify a controlword; the five masks are exclusive when bit 7 is clear."""
    if controlword & 0x82 == 0x00:
        return _Command.DISABLE_VOLTAGE
    if controlword & 0x86 == 0x02:
        return _Command.QUICK_STOP
    if controlword & 0x87 == 0x06:
        return _Command.SHUTDOWN
    if controlword & 0x8F == 0x07:
        return _Command.SWITCH_ON
    if controlword & 0x8F == 0x0F:
        return _Command.ENABLE_OPERATION
    return _Command.NONE


# Controlword-driven transitions of the states where the command alone decides.
_TABLE: dict[tuple[State, _Command], State] = {
    (State.SWITCH_ON_DISABLED, _Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 2
    (State.READY_TO_SWITCH_ON, _Command.SWITCH_ON): State.SWITCHED_ON,  # 3
    (State.READY_TO_SWITCH_ON, _Command.ENABLE_OPERATION): State.SWITCHED_ON,  # 3 (then 4)
    (State.READY_TO_SWITCH_ON, _Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 7
    (State.READY_TO_SWITCH_ON, _Command.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 7
    (State.SWITCHED_ON, _Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 4
    (State.SWITCHED_ON, _Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 6
    (State.SWITCHED_ON, _Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 10
    (State.SWITCHED_ON, _Command.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 10
    (State.OPERATION_ENABLED, _Command.SWITCH_ON): State.SWITCHED_ON,  # 5
    (State.OPERATION_ENABLED, _Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 8
    (State.OPERATION_ENABLED, _Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 9
    (State.OPERATION_ENABLED, _Command.QUICK_STOP): State.QUICK_STOP_ACTIVE,  # 11
}


def drive_transition(
    state: State, controlword: int, last_controlword: int, quick_stop_done: bool = True
) -> State:
    """The drive's state after it evaluates ``controlword`` (the simulated device side).

    One transition per call, by the command bits of the CiA 402 masks; a word with bit 7
    set carries no command. Automatic transitions: not ready to switch on → switch on
    disabled (1), fault reaction active → fault (14), quick stop active → switch on
    disabled once ``quick_stop_done`` (the motor has stopped, 12) unless the word
    re-enables (16, modelling a quick stop option that permits it). Fault → switch on
    disabled only on the 0→1 edge of bit 7 against ``last_controlword`` (15); a held bit
    resets nothing. Ready to switch on with enable operation goes to switched on, and on to
    operation enabled at the next evaluation (3 then 4). Faults themselves (13) are raised
    by the drive model, not by a controlword. ``ValueError`` for ``UNKNOWN``.
    """
    if state is State.NOT_READY_TO_SWITCH_ON:
        return State.SWITCH_ON_DISABLED
    if state is State.FAULT_REACTION_ACTIVE:
        return State.FAULT
    if state is State.FAULT:
        rising = bool(controlword & CW_FAULT_RESET) and not last_controlword & CW_FAULT_RESET
        return State.SWITCH_ON_DISABLED if rising else State.FAULT
    if state is State.UNKNOWN:
        raise ValueError("a drive is never in the UNKNOWN state")
    command = _command(controlword)
    if state is State.QUICK_STOP_ACTIVE:
        if command is _Command.ENABLE_OPERATION:
            return State.OPERATION_ENABLED
        if command is _Command.DISABLE_VOLTAGE or quick_stop_done:
            return State.SWITCH_ON_DISABLED
        return State.QUICK_STOP_ACTIVE
    return _TABLE.get((state, command), state)


def is_enabled(state: State) -> bool:
    """True in operation enabled only: the one state in which the drive follows the
    master's torque target (quick stop active brakes on its own ramp)."""
    return state is State.OPERATION_ENABLED
