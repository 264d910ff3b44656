"""The CiA 402 state machine: statusword decoding, the master's controlwords against the
drive's transitions, the fault-reset edge and quick stop."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmcd.drives import cia402
from dmcd.drives.cia402 import State

PROPERTY = settings(
    max_examples=300, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

# The docs/canopen.md table: state -> (mask, value).
TABLE = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}
REAL_STATES = list(TABLE)
TARGETS = [
    State.SWITCH_ON_DISABLED,
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.OPERATION_ENABLED,
    State.QUICK_STOP_ACTIVE,
]
MAX_STEPS = 6


# --- decode and statusword -------------------------------------------------------------


@pytest.mark.parametrize("state", REAL_STATES, ids=lambda s: s.name)
def test_decode_table_rows(state: State) -> None:
    """Each row's value decodes to its state, also with warning/remote/target reached set."""
    _, value = TABLE[state]
    assert cia402.decode(value) is state
    assert cia402.decode(value | 0x0200) is state
    assert cia402.decode(value | 0x0E90) is state


@pytest.mark.parametrize(
    ("word", "state"),
    [
        (0x0250, State.SWITCH_ON_DISABLED),  # remote, voltage enabled
        (0x0637, State.OPERATION_ENABLED),  # remote, target reached
        (0x0231, State.READY_TO_SWITCH_ON),
        (0x0233, State.SWITCHED_ON),
        (0x0217, State.QUICK_STOP_ACTIVE),
        (0x0218, State.FAULT),
        (0x021F, State.FAULT_REACTION_ACTIVE),
        (0x0001, State.UNKNOWN),  # bit 0 alone matches no state
        (0x0003, State.UNKNOWN),
        (0x0005, State.UNKNOWN),
        (0xFFFF, State.UNKNOWN),  # 0x4F -> 0x4F, 0x6F -> 0x6F: no row
    ],
)
def test_decode_known_words(word: int, state: State) -> None:
    assert cia402.decode(word) is state


@PROPERTY
@given(state=st.sampled_from(REAL_STATES), noise=st.integers(0, 0xFFFF))
def test_decode_ignores_bits_outside_the_mask(state: State, noise: int) -> None:
    """Any bits 4-15 outside a state's mask leave its decoding unchanged."""
    mask, value = TABLE[state]
    extra = noise & 0xFFF0 & ~mask
    assert cia402.decode(value | extra) is state


@PROPERTY
@given(word=st.integers(0, 0xFFFF))
def test_every_word_decodes(word: int) -> None:
    """Every 16-bit word decodes without raising, consistently with the table's masks."""
    state = cia402.decode(word)
    if state is State.UNKNOWN:
        assert all(word & m != v for m, v in TABLE.values())
    else:
        mask, value = TABLE[state]
        assert word & mask == value


def test_decode_full_16_bit_space_is_a_partition() -> None:
    """Exhaustively: no word matches two rows, so the decoding order cannot matter."""
    for word in range(0x10000):
        matches = [s for s, (m, v) in TABLE.items() if word & m == v]
        assert len(matches) <= 1
        assert cia402.decode(word) is (matches[0] if matches else State.UNKNOWN)


@pytest.mark.parametrize("state", REAL_STATES, ids=lambda s: s.name)
def test_statusword_round_trip(state: State) -> None:
    word = cia402.statusword(state)
    assert cia402.decode(word) is state
    assert word & cia402.SW_REMOTE
    voltage = state in (State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
    assert bool(word & cia402.SW_VOLTAGE_ENABLED) is voltage


@pytest.mark.parametrize(
    ("state", "word"),
    [
        (State.NOT_READY_TO_SWITCH_ON, 0x0200),
        (State.SWITCH_ON_DISABLED, 0x0240),
        (State.READY_TO_SWITCH_ON, 0x0221),
        (State.SWITCHED_ON, 0x0233),
        (State.OPERATION_ENABLED, 0x0237),
        (State.QUICK_STOP_ACTIVE, 0x0217),
        (State.FAULT_REACTION_ACTIVE, 0x020F),
        (State.FAULT, 0x0208),
    ],
)
def test_statusword_canonical_values(state: State, word: int) -> None:
    assert cia402.statusword(state) == word


@PROPERTY
@given(state=st.sampled_from(REAL_STATES), noise=st.integers(0, 0xFFFF))
def test_statusword_extra_round_trip(state: State, noise: int) -> None:
    mask, _ = TABLE[state]
    extra = noise & ~mask & 0xFFFF
    word = cia402.statusword(state, extra)
    assert word & extra == extra
    assert cia402.decode(word) is state


def test_statusword_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="CiA 402 state"):
        cia402.statusword(State.UNKNOWN)
    with pytest.raises(ValueError, match="mask 0x6F"):
        cia402.statusword(State.OPERATION_ENABLED, 0x0040)  # would read as another state
    with pytest.raises(ValueError, match="16-bit"):
        cia402.statusword(State.FAULT, 0x10000)
    with pytest.raises(ValueError, match="16-bit"):
        cia402.statusword(State.FAULT, -1)
    assert cia402.statusword(State.OPERATION_ENABLED, cia402.SW_TARGET_REACHED) == 0x0637


def test_is_enabled_only_in_operation_enabled() -> None:
    assert [s for s in State if cia402.is_enabled(s)] == [State.OPERATION_ENABLED]


# --- the drive's transitions ----------------------------------------------------------

QS, SOD, RTSO, SO, OE = (
    State.QUICK_STOP_ACTIVE,
    State.SWITCH_ON_DISABLED,
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.OPERATION_ENABLED,
)


@pytest.mark.parametrize(
    ("number", "state", "word", "last", "done", "after"),
    [
        (1, State.NOT_READY_TO_SWITCH_ON, 0x0000, 0x0000, True, SOD),
        (1, State.NOT_READY_TO_SWITCH_ON, 0x000F, 0x0000, True, SOD),
        (2, SOD, 0x0006, 0x0000, True, RTSO),
        (3, RTSO, 0x0007, 0x0006, True, SO),
        (3, RTSO, 0x000F, 0x0006, True, SO),  # switch on + enable: 3 now, 4 next time
        (4, SO, 0x000F, 0x0007, True, OE),
        (5, OE, 0x0007, 0x000F, True, SO),
        (6, SO, 0x0006, 0x0007, True, RTSO),
        (7, RTSO, 0x0000, 0x0006, True, SOD),
        (7, RTSO, 0x0002, 0x0006, True, SOD),
        (8, OE, 0x0006, 0x000F, True, RTSO),
        (9, OE, 0x0000, 0x000F, True, SOD),
        (10, SO, 0x0000, 0x0007, True, SOD),
        (10, SO, 0x0002, 0x0007, True, SOD),
        (11, OE, 0x0002, 0x000F, False, QS),
        (11, OE, 0x0002, 0x000F, True, QS),  # the stop starts; completion is the next step
        (12, QS, 0x0002, 0x0002, True, SOD),
        (12, QS, 0x0000, 0x0002, False, SOD),  # disable voltage does not wait for the stop
        (14, State.FAULT_REACTION_ACTIVE, 0x000F, 0x000F, True, State.FAULT),
        (15, State.FAULT, 0x0080, 0x0000, True, SOD),
        (15, State.FAULT, 0x008F, 0x000F, True, SOD),  # the edge counts, not the other bits
        (16, QS, 0x000F, 0x0002, False, OE),
        (16, QS, 0x000F, 0x0002, True, OE),  # re-enabling wins over completion
    ],
)
def test_drive_transition_table(
    number: int, state: State, word: int, last: int, done: bool, after: State
) -> None:
    """Each numbered CiA 402 transition, spot-checked."""
    assert cia402.drive_transition(state, word, last, quick_stop_done=done) is after, number


@pytest.mark.parametrize(
    ("state", "word", "last", "done"),
    [
        (SOD, 0x0007, 0x0000, True),  # switch on from switch on disabled: nothing
        (SOD, 0x000F, 0x0000, True),
        (SOD, 0x0002, 0x0000, True),
        (RTSO, 0x0006, 0x0006, True),
        (SO, 0x0007, 0x0007, True),
        (OE, 0x000F, 0x000F, True),
        (QS, 0x0002, 0x0002, False),  # still braking
        (QS, 0x0006, 0x0002, False),  # shutdown is no transition out of quick stop
        (State.FAULT, 0x0000, 0x0000, True),
        (State.FAULT, 0x000F, 0x0000, True),
        (State.FAULT, 0x0080, 0x0080, True),  # held bit 7: no edge
        (OE, 0x008F, 0x000F, True),  # bit 7 set: no command at all
    ],
)
def test_drive_transition_holds(state: State, word: int, last: int, done: bool) -> None:
    assert cia402.drive_transition(state, word, last, quick_stop_done=done) is state


COMMANDS = {  # name: (value, mask) per CiA 402
    "shutdown": (0x06, 0x87),
    "switch_on": (0x07, 0x8F),
    "enable_operation": (0x0F, 0x8F),
    "disable_voltage": (0x00, 0x82),
    "quick_stop": (0x02, 0x86),
}


@PROPERTY
@given(
    state=st.sampled_from([SOD, RTSO, SO, OE, QS]),
    command=st.sampled_from(sorted(COMMANDS)),
    noise=st.integers(0, 0xFFFF),
    last=st.integers(0, 0xFFFF),
    done=st.booleans(),
)
def test_drive_transition_ignores_bits_outside_the_command_mask(
    state: State, command: str, noise: int, last: int, done: bool
) -> None:
    """Halt, mode-specific and reserved bits do not change what a command does."""
    value, mask = COMMANDS[command]
    word = value | (noise & ~mask & 0xFFFF)
    expected = cia402.drive_transition(state, value, last, quick_stop_done=done)
    assert cia402.drive_transition(state, word, last, quick_stop_done=done) is expected


@pytest.mark.parametrize("state", [SOD, RTSO, SO, OE], ids=lambda s: s.name)
@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("last", [0x0000, 0x0080])
def test_bit_7_set_carries_no_command(state: State, command: str, last: int) -> None:
    """Every command mask includes bit 7: with it set (edge or not) nothing changes."""
    value, _ = COMMANDS[command]
    assert cia402.drive_transition(state, value | 0x80, last) is state


def test_drive_transition_rejects_unknown() -> None:
    with pytest.raises(ValueError, match="UNKNOWN"):
        cia402.drive_transition(State.UNKNOWN, 0x0006, 0x0000)


def test_held_fault_reset_resets_once() -> None:
    """A fault reset held high resets one fault; the next fault needs a new 0->1 edge."""
    state = cia402.drive_transition(State.FAULT, 0x0080, 0x0000)
    assert state is SOD
    # a new fault while the master still holds 0x80
    state = cia402.drive_transition(State.FAULT_REACTION_ACTIVE, 0x0080, 0x0080)
    assert state is State.FAULT
    for _ in range(3):
        state = cia402.drive_transition(state, 0x0080, 0x0080)
        assert state is State.FAULT
    state = cia402.drive_transition(state, 0x0000, 0x0080)
    assert state is State.FAULT
    assert cia402.drive_transition(state, 0x0080, 0x0000) is SOD


# --- the master against the drive -----------------------------------------------------


def drive_to(
    start: State, target: State, last: int, done: bool = True, steps: int = MAX_STEPS
) -> list[tuple[int, State]]:
    """Run master and drive in lockstep until the drive reports ``target``; the trace."""
    state, trace = start, list[tuple[int, State]]()
    for _ in range(steps):
        if state is target:
            return trace
        word = cia402.next_controlword(state, target, last)
        state = cia402.drive_transition(state, word, last, quick_stop_done=done)
        trace.append((word, state))
        last = word
    assert state is target, f"{start.name} -> {target.name} not reached: {trace}"
    return trace


def reachable(start: State, target: State) -> bool:
    """Quick stop active is reached only from operation enabled (a stop never energises)."""
    return target is not QS or start in (OE, QS)


@pytest.mark.parametrize("target", TARGETS, ids=lambda s: s.name)
@pytest.mark.parametrize("start", REAL_STATES, ids=lambda s: s.name)
@pytest.mark.parametrize("last", [0x0000, 0x0080, 0x000F, 0x008F])
def test_master_reaches_every_target(start: State, target: State, last: int) -> None:
    """From every state (fault included, through the reset edge) within MAX_STEPS."""
    if not reachable(start, target):
        trace = _run(start, target, last, MAX_STEPS, done=False)
        assert all(s is not OE for _, s in trace)
        assert trace[-1][1] is SOD
        return
    drive_to(start, target, last, done=target is not QS)
    # and it holds there
    state, word = target, cia402.next_controlword(target, target, last)
    done = target is not QS
    assert cia402.drive_transition(state, word, word, quick_stop_done=done) is target


def _run(start: State, target: State, last: int, steps: int, done: bool) -> list[tuple[int, State]]:
    """Run master and drive in lockstep for ``steps`` steps; the trace."""
    state, trace = start, list[tuple[int, State]]()
    for _ in range(steps):
        word = cia402.next_controlword(state, target, last)
        state = cia402.drive_transition(state, word, last, quick_stop_done=done)
        trace.append((word, state))
        last = word
    return trace


def test_enable_sequence_from_boot() -> None:
    """Boot to operation enabled: the textbook 0x00, 0x06, 0x07, 0x0F."""
    trace = drive_to(State.NOT_READY_TO_SWITCH_ON, OE, 0x0000)
    assert trace == [(0x0000, SOD), (0x0006, RTSO), (0x0007, SO), (0x000F, OE)]


def test_fault_reset_sequence() -> None:
    """Out of fault with bit 7 still high from before: 0x00 first, then the 0x80 edge."""
    assert drive_to(State.FAULT, OE, 0x0080) == [
        (0x0000, State.FAULT),
        (0x0080, SOD),
        (0x0006, RTSO),
        (0x0007, SO),
        (0x000F, OE),
    ]


def test_fault_reset_alternates_while_the_drive_stays_faulted() -> None:
    """A drive that ignores the reset (EPOS after 0x8130) sees a fresh edge every 2nd word."""
    words, last = [], 0x000F
    for _ in range(6):
        last = cia402.next_controlword(State.FAULT, OE, last)
        words.append(last)
    assert words == [0x80, 0x00, 0x80, 0x00, 0x80, 0x00]


def test_quick_stop_from_operation_enabled() -> None:
    """Quick stop: operation enabled -> quick stop active while braking -> switch on disabled."""
    word = cia402.next_controlword(OE, QS, 0x000F)
    assert word == cia402.CW_QUICK_STOP
    state = cia402.drive_transition(OE, word, 0x000F, quick_stop_done=False)
    assert state is QS
    for _ in range(3):  # braking: the master holds the quick stop
        word = cia402.next_controlword(state, QS, word)
        state = cia402.drive_transition(state, word, word, quick_stop_done=False)
        assert state is QS
        assert not cia402.is_enabled(state)
    state = cia402.drive_transition(state, word, word, quick_stop_done=True)
    assert state is SOD


def test_quick_stop_then_re_enable() -> None:
    """Transition 16: back to operation enabled out of quick stop, in one word."""
    assert cia402.next_controlword(QS, OE, 0x0002) == cia402.CW_ENABLE_OPERATION
    assert cia402.next_controlword(QS, SO, 0x0002) == cia402.CW_DISABLE_VOLTAGE
    assert drive_to(QS, OE, 0x0002, done=False) == [(0x000F, OE)]


def test_next_controlword_rejects_bad_targets() -> None:
    for target in (
        State.NOT_READY_TO_SWITCH_ON,
        State.FAULT_REACTION_ACTIVE,
        State.FAULT,
        State.UNKNOWN,
    ):
        with pytest.raises(ValueError, match="target must be one of"):
            cia402.next_controlword(SOD, target, 0)


@pytest.mark.parametrize(
    "state", [State.UNKNOWN, State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON]
)
def test_waiting_states_ask_for_disable_voltage(state: State) -> None:
    """Unknown, fault reaction and not ready: 0x0000 for every target, bit 7 kept low."""
    for target in TARGETS:
        for last in (0x0000, 0x0080, 0x000F):
            assert cia402.next_controlword(state, target, last) == 0x0000


@PROPERTY
@given(
    start=st.sampled_from(REAL_STATES),
    targets=st.lists(st.sampled_from(TARGETS), min_size=1, max_size=8),
    last=st.integers(0, 0xFFFF),
    dones=st.lists(st.booleans(), min_size=64, max_size=64),
    faults=st.lists(st.integers(0, 63), max_size=3),
)
def test_master_never_enables_unasked_and_always_arrives(
    start: State, targets: list[State], last: int, dones: list[bool], faults: list[int]
) -> None:
    """Random target changes, quick stops that take random time and injected faults:
    the drive is in operation enabled only when the master asks for it, and after the
    last change it reaches the last target (or switch on disabled for an unreachable
    quick stop) within MAX_STEPS plus the quick stop's braking time."""
    state, step = start, 0
    per_target = len(dones) // len(targets)
    for target in targets:
        for _ in range(per_target):
            if step in faults and state is not State.NOT_READY_TO_SWITCH_ON:
                state = State.FAULT_REACTION_ACTIVE  # transition 13, raised by the drive
            word = cia402.next_controlword(state, target, last)
            state = cia402.drive_transition(state, word, last, quick_stop_done=dones[step])
            if state is OE:
                assert target is OE, (target, word)
            last = word
            step += 1
    target = targets[-1]
    goal = target if reachable(state, target) else SOD
    for _ in range(MAX_STEPS):
        if state is goal:
            break
        word = cia402.next_controlword(state, target, last)
        state = cia402.drive_transition(state, word, last, quick_stop_done=True)
        last = word
    if target is QS and state is SOD:
        return  # a quick stop completes into switch on disabled
    assert state is goal
