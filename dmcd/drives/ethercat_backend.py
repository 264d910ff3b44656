"""The EtherCAT backend of the drive interface: EPOS3 70/10 EtherCAT slaves through SOEM.

Two classes, as on CAN (``dmcd.drives.canopen_backend``): :class:`EthercatBus`, one
network interface and SOEM master (its one process-data frame per cycle, the
working-counter check, the AL states, the anomaly counters, the mailbox between
cycles), and :class:`EthercatDrives`, one pair of slaves on it (their CiA 402 states,
targets, faults, the output codec). The chain's slaves, in chain order, are positions
1..N; an axis's ``drives.node_ids`` name the positions of its two slaves (the default
(1, 2) is the first two slaves next to the master; a second axis on the same interface
takes e.g. (3, 4)).

Set-up (``open_chain``), as the slaves' drive profile (``drives.profile``, an EtherCAT
one: ``epos3-ethercat``, ``dmcd.drives.profiles``) says: the interface opened,
``config_init`` (SOEM brings every slave to PRE-OP), the count and each slave's identity
in its SII checked against the profile's (vendor 0xFB, product 0x64400000;
``drives.product_code`` pins the product; a mismatch is refused naming both), then per
slave over CoE in PRE-OP (``configure_slave``, SOEM's PRE-OP → SAFE-OP hook, so
``reconfig`` runs it again): the identity again from the dictionary (0x1018:1/:2,
0x1000), power stage off, RxPDO 0x1600 (controlword 0x6040, the profile's torque target
0x6071) into 0x1C12, TxPDO 0x1A00 (statusword 0x6041, position actual 0x6064, torque
actual 0x6077) into 0x1C13, each written clear count → entries → count, the
interpolation period 0x60C2 = the cycle, abort-connection 0x6007 (where the object
exists), then what ``dmcd.drives.epos3.configure_torque`` does on CAN too: polarity
0x607E where the profile has it (the real EPOS3 has none: EPOS Studio's direction), the
mode 0x6060 = 10 (CST), the rated torque (``epos3-ethercat``: 0x2076, read-only, µN·m,
read and refused unless it is ``drives.rated_torque_nm`` within 1 %) and, as there is
no 0x6072, the output current limit 0x6410:2 = ``drives.current_limit_a`` as the drive's
own limit beside dmcd's clamp; all read back (and the mode display 0x6061). Then
``config_map``, the SM (process-data) watchdog written (ESC 0x0420, in units of the
divider 0x0400) and read back with SM2's watchdog enable bit, SAFE-OP, OP
(``state_check``).

Synchronisation: SM-synchronous (the slave acts on the frame's arrival, SM2 event), not
DC SYNC0. Why: dmcd's cycle has the same shape as on CAN, where the SYNC frame is the
sampling instant: the drives latch their encoders when the master's frame arrives, and
a torque written after cycle k acts from the frame of cycle k+1. DC SYNC0 would sample
at the slaves' own clock ticks instead, which is only better when the master's frame
reliably arrives well before every tick; a Python master on a plain Linux jitters by
±100 µs (SOEM's own figure), so a late frame would miss its tick and its torque act a
whole period late, with nothing in the process data saying so. SOEM's DC also needs the
master to steer its cycle to the reference clock every cycle (the ``dc_time`` PI loop).
The EPOS3 70/10 EtherCAT lists DC for its cyclic modes; whether its firmware also runs
CST SM-synchronous (0x1C32:1 = 1) could not be verified from public documents here and
must be checked on the drive: a drive that insists on DC refuses SAFE-OP (AL status
code 0x0030/0x0036, decoded below) and the open fails naming it.

The cycle: ``start_cycle`` sends the process-data frame (SOEM's LRW: the outputs the
previous cycle's ``command`` set, the inputs' placeholders), ``gather`` receives it
(``receive_processdata`` with ``rx_timeout_s``) and checks the working counter against
SOEM's ``expected_wkc``: a wrong one is missing feedback for every pair on the bus
(counted ``wrong_wkc``; the runner's ``max_missed_feedback`` turns a run of them into a
fault) and asks for an AL state read between cycles. Inputs are unpacked with the CAN
TPDO's precompiled codec (the same three objects), outputs packed with the RPDO's.

Between cycles (``report``, which the daemon calls from its idle time) and never in a
cycle: the slaves' out mailboxes are read for EMCY (a CoE emergency latches a fault as
on CAN), and, after a wrong working counter, the AL states are read and a slave out of
OP is a latched bus fault naming its AL status code (``AL_STATUS_CODES``).

``reset`` clears the fault and, for slaves out of OP, acknowledges the AL error and
requests OP again (SAFE-OP → OP); the CiA 402 fault reset goes out in the cycle's
controlword as on CAN. ``resetup`` takes the pair's slaves to PRE-OP, runs their whole
CoE set-up again (SOEM's ``reconfig``) and brings them back to OP.
"""

from __future__ import annotations

import math
import struct
import threading
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import structlog

from dmcd.drives import cia402
from dmcd.drives.anomalies import report_grown
from dmcd.drives.canopen_backend import HOLD_WORD, SW_FOLLOWS, BusHold
from dmcd.drives.epos3 import (
    ABORT_OPTION,
    RPDO1,
    TPDO1,
    DriveSetupError,
    ObjectAccess,
    check_identity,
    configure_torque,
    identity_error,
    mode_spec,
    write_interpolation_period,
)
from dmcd.drives.interface import Feedback
from dmcd.drives.profiles import DEFAULT_ETHERCAT_PROFILE, DriveProfile, profile
from dmcd.drives.units import INT16_MAX, Units

log = structlog.get_logger("dmcd.drives")

RX_PDO = 0x1600
TX_PDO = 0x1A00
RX_ASSIGN = 0x1C12
TX_ASSIGN = 0x1C13
CONTROLWORD, STATUSWORD, POSITION_ACTUAL = 0x60400010, 0x60410010, 0x60640020
# the outputs: controlword, the profile's torque target (0x6071 ‰ of the rated torque);
# the inputs: statusword, position actual, its torque actual (0x6077): the CAN codecs
assert RPDO1.size == 4 and TPDO1.size == 8

# SOEM's state numbers (pysoem.*_STATE), here so that nothing but ``open_chain`` imports it
INIT, PRE_OP, SAFE_OP, OP, STATE_ERROR = 0x01, 0x02, 0x04, 0x08, 0x10

ESC_WD_DIVIDER = 0x0400  # watchdog divider: one tick is 40 ns × (value + 2)
ESC_WD_PROCESS_DATA = 0x0420  # the SM watchdog time, in ticks
ESC_SM2_CONTROL = 0x0814  # sync manager 2 (outputs) control byte: bit 6 watchdog enable
SM_WATCHDOG_ENABLE = 0x40

AL_STATUS_CODES: dict[int, str] = {
    0x0000: "no error",
    0x0001: "unspecified error",
    0x0002: "no memory",
    0x0011: "invalid requested state change",
    0x0012: "unknown requested state",
    0x0013: "bootstrap not supported",
    0x0014: "no valid firmware",
    0x0015: "invalid mailbox configuration (bootstrap)",
    0x0016: "invalid mailbox configuration",
    0x0017: "invalid sync manager configuration",
    0x0018: "no valid inputs available",
    0x0019: "no valid outputs",
    0x001A: "synchronization error",
    0x001B: "sync manager watchdog (no process data in time)",
    0x001C: "invalid sync manager types",
    0x001D: "invalid output configuration",
    0x001E: "invalid input configuration",
    0x001F: "invalid watchdog configuration",
    0x0020: "slave needs cold start",
    0x0021: "slave needs INIT",
    0x0022: "slave needs PRE-OP",
    0x0023: "slave needs SAFE-OP",
    0x0024: "invalid input mapping",
    0x0025: "invalid output mapping",
    0x0026: "inconsistent settings",
    0x0027: "free run not supported",
    0x0028: "sync mode not supported",
    0x0029: "free run needs 3-buffer mode",
    0x002A: "background watchdog",
    0x002B: "no valid inputs and outputs",
    0x002C: "fatal sync error (no SYNC signals)",
    0x002D: "no sync error",
    0x0030: "invalid DC SYNC configuration",
    0x0031: "invalid DC latch configuration",
    0x0032: "PLL error",
    0x0033: "DC sync IO error",
    0x0034: "DC sync timeout",
    0x0035: "DC invalid sync cycle time",
    0x0036: "DC SYNC0 cycle time",
    0x0037: "DC SYNC1 cycle time",
    0x0050: "EEPROM no access",
    0x0051: "EEPROM error",
    0x0060: "slave restarted locally",
}
"""AL status codes (ETG.1000.6, as SOEM's ``ec_ALstatuscode2string`` lists them)."""

STATE_NAMES = {INIT: "INIT", PRE_OP: "PRE-OP", 0x03: "BOOT", SAFE_OP: "SAFE-OP", OP: "OP"}


def al_status_text(code: int) -> str:
    """``0x001B sync manager watchdog (...)``: a code as faults and messages name it."""
    return f"0x{code:04X} {AL_STATUS_CODES.get(code, 'unknown AL status code')}"


def _plausible(state: int) -> bool:
    """An AL status as a slave can report it: INIT, PRE-OP, BOOT, SAFE-OP or OP (+ ERROR)."""
    return state & ~STATE_ERROR in STATE_NAMES


def state_text(state: int) -> str:
    """``SAFE-OP + ERROR``: an AL status (state bits and the error flag) in words."""
    name = STATE_NAMES.get(state & 0x0F, f"state 0x{state & 0x0F:X}")
    return f"{name} + ERROR" if state & STATE_ERROR else name


# -- the slave as SOEM gives it (pysoem.CdefSlave): what this module uses of it -------------


class SlaveLike(Protocol):
    """What this module uses of a ``pysoem.CdefSlave`` (a fake in the unit tests)."""

    man: int
    id: int
    name: str
    state: int
    al_status: int
    output: bytes

    @property
    def input(self) -> bytes: ...

    def sdo_read(self, index: int, subindex: int, size: int = 0) -> bytes: ...

    def sdo_write(self, index: int, subindex: int, data: bytes) -> None: ...


@dataclass(frozen=True)
class EcatSetup:
    """What one slave is set up with (from the ``drives`` section and the period)."""

    position: int  # in the chain, 1 = next to the master
    abort_connection: str
    rated_torque_mnm: int
    max_torque_permille: int
    period_us: int
    polarity: int = 0
    watchdog_ms: float = 100.0  # the SM watchdog: no process data this long → SAFE-OP
    sdo_timeout_s: float = 0.5
    profile: str = DEFAULT_ETHERCAT_PROFILE  # dmcd.drives.profiles: what differs
    mode: str = "cst"
    rated_torque_nm: float = 0.0  # 0: rated_torque_mnm / 1000 (a drive's own is compared)
    current_limit_ma: int = 20000  # the output current limit (where the profile writes it)
    product_code: int | None = None  # pins 0x1018:2 exactly (drives.product_code)


class Coe(ObjectAccess):
    """CoE SDO access to one slave through SOEM (``dmcd.drives.epos3.ObjectAccess``:
    every failure a ``DriveSetupError`` naming the slave and the step, ``written`` for
    the read-back)."""

    def __init__(self, slave: SlaveLike, position: int) -> None:
        super().__init__(f"EtherCAT slave {position}")
        self.slave = slave
        self.position = position

    def _upload(self, index: int, sub: int, size: int) -> bytes:
        return bytes(self.slave.sdo_read(index, sub, size))

    def _download(self, index: int, sub: int, data: bytes) -> None:
        self.slave.sdo_write(index, sub, data)

    def _abort_code(self, exc: BaseException) -> int | None:
        code = getattr(exc, "abort_code", None)  # pysoem.SdoError
        return code if isinstance(code, int) else None

    def map_pdo(self, assign: int, pdo: int, entries: tuple[int, ...]) -> None:
        """The standard sequence: assignment count 0, mapping count 0, the entries, the
        mapping count, the assignment entry, the assignment count."""
        self.write(assign, 0, "<B", 0)
        self.write(pdo, 0, "<B", 0)
        for sub, entry in enumerate(entries, start=1):
            self.write(pdo, sub, "<I", entry)
        self.write(pdo, 0, "<B", len(entries))
        self.write(assign, 1, "<H", pdo)
        self.write(assign, 0, "<B", 1)


def check_chain(slaves: Sequence[SlaveLike], setups: Mapping[int, EcatSetup]) -> None:
    """The chain has a slave at every position ``setups`` names, each with the identity
    of its profile in its SII (vendor, product code; ``product_code`` pins it)."""
    wanted = max(setups)
    if len(slaves) < wanted:
        raise DriveSetupError(
            f"EtherCAT: {len(slaves)} slave(s) found, the configuration needs {wanted} "
            "(drives.node_ids are chain positions 1..N)"
        )
    for pos, setup in sorted(setups.items()):
        s = slaves[pos - 1]
        prof = ethercat_profile(setup, f"EtherCAT slave {pos}")
        error = identity_error(f"EtherCAT slave {pos} ({s.name!r}, SII)", s.man, s.id, prof,
                               setup.product_code)  # fmt: skip
        if error is not None:
            raise error


def ethercat_profile(setup: EcatSetup, who: str) -> DriveProfile:
    """The set-up's profile; an error unless it is an EtherCAT drive's."""
    prof = profile(setup.profile)
    if prof.transport != "ethercat":
        raise DriveSetupError(f"{who}: drives.profile {prof.name} is a {prof.transport} "
                              "drive, not an EtherCAT one")  # fmt: skip
    return prof


def configure_slave(slave: SlaveLike, setup: EcatSetup) -> Coe:
    """The CoE set-up of one slave in PRE-OP (see the module docstring), read back."""
    coe = Coe(slave, setup.position)
    prof = ethercat_profile(setup, coe.who)
    spec = mode_spec(prof, setup.mode, coe.who)

    def step(name: str) -> None:
        coe.step = name

    step("identity check (0x1018, 0x1000)")
    check_identity(coe, prof, setup.product_code)
    step("power stage off (controlword: disable voltage)")
    coe.write(0x6040, 0, "<H", cia402.CW_DISABLE_VOLTAGE)
    step("RxPDO 0x1600 (controlword, target torque) into 0x1C12")
    coe.map_pdo(RX_ASSIGN, RX_PDO, (CONTROLWORD, spec.target))
    step("TxPDO 0x1A00 (statusword, position actual, torque actual) into 0x1C13")
    coe.map_pdo(TX_ASSIGN, TX_PDO, (STATUSWORD, POSITION_ACTUAL, spec.actual))
    step("interpolation period 0x60C2")
    write_interpolation_period(coe, setup.period_us)
    step("abort connection option 0x6007")
    coe.write_unless_absent(0x6007, 0, "<h", ABORT_OPTION[setup.abort_connection])
    configure_torque(coe, prof, spec, setup, step)
    step("read-back")
    coe.read_back(((0x6061, 0, "<b", spec.code, " to 0x6060"),))
    return coe


def watchdog_ticks(watchdog_ms: float, divider: int) -> int:
    """0x0420 for ``watchdog_ms`` at divider 0x0400 (a tick is 40 ns × (divider + 2));
    ``DriveSetupError`` outside 1..65535 ticks."""
    tick_ns = 40 * (divider + 2)
    ticks = round(watchdog_ms * 1e6 / tick_ns)
    if not 1 <= ticks <= 0xFFFF:
        raise DriveSetupError(
            f"SM watchdog {watchdog_ms} ms is {ticks} ticks of {tick_ns} ns: 0x0420 takes "
            f"1..65535 ({tick_ns * 0xFFFF / 1e6:.1f} ms at most with divider {divider})"
        )
    return ticks


def configure_watchdog(slave: Any, position: int, watchdog_ms: float) -> float:
    """Write the SM watchdog time, read it back with SM2's watchdog enable; the time (ms)."""
    divider = struct.unpack("<H", slave._fprd(ESC_WD_DIVIDER, 2))[0]
    ticks = watchdog_ticks(watchdog_ms, divider)
    slave._fpwr(ESC_WD_PROCESS_DATA, struct.pack("<H", ticks))
    got = struct.unpack("<H", slave._fprd(ESC_WD_PROCESS_DATA, 2))[0]
    control = slave._fprd(ESC_SM2_CONTROL, 1)[0]
    if got != ticks:
        raise DriveSetupError(f"EtherCAT slave {position}: SM watchdog 0x0420: wrote {ticks}, "
                              f"read {got}")  # fmt: skip
    if not control & SM_WATCHDOG_ENABLE:
        raise DriveSetupError(
            f"EtherCAT slave {position}: SM2 control 0x{control:02X} has its watchdog "
            "disabled (bit 6): the slave would not react to a dead master"
        )
    return float(got * 40 * (divider + 2) / 1e6)


# -- the bus and the pairs on it ------------------------------------------------------------

ENABLED = cia402.State.OPERATION_ENABLED
_UNKNOWN = cia402.State.UNKNOWN
_FAULT = cia402.State.FAULT
_CW_DISABLE_VOLTAGE = cia402.CW_DISABLE_VOLTAGE
_STATE_OF_BITS = tuple(cia402.decode(bits) for bits in range(0x80))
_HOLD_BY_STATE = tuple(
    HOLD_WORD.get(cia402.State(n), cia402.CW_DISABLE_VOLTAGE) for n in range(len(cia402.State))
)
_unpack_in = TPDO1.unpack_from
_pack_out = RPDO1.pack
_IN_SIZE = TPDO1.size
_floor = math.floor
_feedback_of = tuple.__new__


@dataclass
class SlaveStatus:
    """What the master knows of one slave (the ``DriveStatusView`` of an axis)."""

    node_id: int  # its chain position
    statusword: int = 0
    state: cia402.State = cia402.State.UNKNOWN
    counts: int = 0
    actual: int = 0  # torque actual ‰
    controlword: int = 0
    target: cia402.State = cia402.State.SWITCH_ON_DISABLED
    nmt_state: int = -1  # the AL state read last (0x08 OP): CAN's NMT state's place
    al_status_code: int = 0
    emcy: deque[tuple[float, int, int]] = field(default_factory=lambda: deque(maxlen=32))
    was_enabled: bool = False
    rebooted: bool = False
    not_following: int = 0


class MasterLike(Protocol):
    """What the bus uses of a ``pysoem.Master``."""

    slaves: Any
    state: int
    expected_wkc: int

    def send_processdata(self) -> int: ...

    def receive_processdata(self, timeout: int = 2000) -> int: ...

    def read_state(self) -> int: ...

    def write_state(self) -> int: ...

    def state_check(self, expected_state: int, timeout: int = 50000) -> int: ...

    def close(self) -> None: ...


class EthercatBus:
    """One EtherCAT network interface of the master: its frame per cycle, its slaves."""

    def __init__(
        self, master: MasterLike, period_s: float, rx_timeout_s: float, name: str = ""
    ) -> None:
        self.master = master
        self.name = name
        self.period_s = period_s
        self.rx_timeout_us = max(1, round(rx_timeout_s * 1e6))
        self.expected_wkc = master.expected_wkc
        self.slaves: list[Any] = list(master.slaves)
        self.pairs: list[EthercatDrives] = []
        self.sync_late: Callable[[], bool] | None = None
        self.cycle = 0
        self.t_s = 0.0
        self.cycle_t_s = 0.0
        self.log_offset_s = 0.0
        self.late = False
        self.wkc = 0
        self.wkc_ok = False
        self.check_states = False  # a wrong working counter: read the AL states between
        self.anomalies: Counter[str] = Counter()
        self._reported: Counter[str] = Counter()
        self.frames_out = 0
        self.keeper: Any = None  # StartupKeeper of the hold cycles (dmcd.drives.startup)
        self.closed = False
        # (slave, its status, its pair) in chain order: what gather walks through
        self._inputs: list[tuple[Any, SlaveStatus, EthercatDrives]] = []

    def add(self, pair: EthercatDrives) -> None:
        for d in pair.drives:
            if not 1 <= d.node_id <= len(self.slaves):
                raise ValueError(f"EtherCAT slave position {d.node_id}: the chain on "
                                 f"{self.name} has slaves 1..{len(self.slaves)}")  # fmt: skip
            if any(d.node_id == s.node_id for p in self.pairs for s in p.drives):
                raise ValueError(f"EtherCAT slave {d.node_id} is already on {self.name}")
        self.pairs.append(pair)
        self._inputs = [(self.slaves[d.node_id - 1], d, p) for p in self.pairs for d in p.drives]

    def take_over(self) -> None:
        keeper = self.keeper
        if keeper is None:
            return
        keeper.stop()
        self.keeper = None
        if keeper.error is not None:
            for pair in self.pairs:
                pair._latch(f"start-up hold cycles failed: {keeper.error!r}", "bus")

    # -- the cycle --------------------------------------------------------------------------

    def start_cycle(self, t_s: float) -> None:
        """The process-data frame out: the outputs the last ``command`` set."""
        keeper = self.keeper
        if keeper is not None and keeper.thread is not threading.current_thread():
            self.take_over()  # the cycle's first frame: the start-up hold cycles end
        self.cycle += 1
        self.cycle_t_s = t_s
        self.t_s = t_s + self.log_offset_s
        late = self.sync_late
        self.late = late is not None and late()
        self.master.send_processdata()
        self.frames_out += 1

    def gather(self) -> None:
        """The frame back (up to ``rx_timeout_s``), its working counter checked, the
        inputs decoded; then each pair's feedback."""
        wkc = self.master.receive_processdata(self.rx_timeout_us)
        self.wkc = wkc
        ok = wkc == self.expected_wkc
        self.wkc_ok = ok
        if not ok:
            self.anomalies["wrong_wkc"] += 1
            self.check_states = True
        else:
            for slave, d, pair in self._inputs:
                pair._input(d, slave.input)
        if self.late:
            self.anomalies["late_sync"] += 1
        for pair in self.pairs:
            pair._end_cycle(ok and not self.late)

    # -- between cycles ---------------------------------------------------------------------

    def report(self) -> dict[str, int]:
        """The mailbox (EMCY) and, after a wrong working counter, the AL states; then the
        counters grown since the last report, logged."""
        self.between()
        return report_grown(self.anomalies, self._reported, bus=self.name or None,
                            cycle=self.cycle)  # fmt: skip

    def between(self) -> None:
        """Between cycles only: read every out mailbox once (an EMCY is latched), and
        after a wrong working counter the AL states (a slave out of OP latched)."""
        if self.closed:
            return
        for _, d, pair in self._inputs:
            slave = self.slaves[d.node_id - 1]
            try:
                slave.mbx_receive()
            except Exception as exc:  # pysoem.Emergency: no callback registered
                code = getattr(exc, "error_code", None)
                if code is None:
                    self.anomalies["mailbox_error"] += 1
                else:
                    pair._emcy(d, int(code), int(getattr(exc, "error_reg", 0)))
        if self.check_states:
            self.check_states = False
            self.read_states()

    def read_states(self) -> None:
        """Read every slave's AL state; one of a pair out of OP latches a bus fault. A
        state 0 is no answer (SOEM leaves zeros where its read came back empty, e.g. the
        link down): a bus fault, but not a reason to set the slave up again. A state that
        is no AL state at all is a stale reply: SOEM's ecx_inframe (oshw/linux/nicdrv.c)
        takes any frame whose first datagram's index equals the one awaited, whatever its
        command, so a reply late from before a stall, its index reused since, is read as
        the AL status: read again, up to three times."""
        for _ in range(3):
            self.master.read_state()
            if all(_plausible(self.slaves[d.node_id - 1].state) for _, d, _ in self._inputs):
                break
            self.anomalies["implausible_al_state"] += 1
        for _, d, pair in self._inputs:
            slave = self.slaves[d.node_id - 1]
            d.nmt_state = slave.state
            d.al_status_code = slave.al_status
            if slave.state & 0x0F == 0:
                pair._latch(f"EtherCAT slave {d.node_id}: no answer to the AL status read", "bus")
            elif slave.state != OP:
                pair.needs_setup = pair.needs_setup or slave.state < SAFE_OP
                pair._latch(f"EtherCAT slave {d.node_id}: {state_text(slave.state)}, AL "
                            f"status code {al_status_text(slave.al_status)}", "bus")  # fmt: skip

    def to_op(self, slaves: Sequence[Any], timeout_us: int = 2_000_000) -> None:
        """Acknowledge any AL error and walk ``slaves`` (SAFE-OP or PRE-OP with the
        process data still configured) to OP, the frame going out meanwhile (a slave
        enters OP only with valid outputs). ``DriveSetupError`` naming the state found."""
        import time

        for wanted in (SAFE_OP, OP):
            deadline = time.monotonic() + timeout_us / 1e6
            rewrite_at = 0.0
            while True:
                now = time.monotonic()
                if now >= rewrite_at:  # again every 0.1 s: a request lost on the wire
                    rewrite_at = now + 0.1
                    for s in slaves:
                        if s.state != wanted:
                            # always with the acknowledge bit (0x10 in AL control): a state
                            # read just after a disturbance may not show the error flag
                            s.state = wanted | STATE_ERROR
                            s.write_state()
                self.master.send_processdata()
                self.master.receive_processdata(self.rx_timeout_us)
                self.master.read_state()
                if all(s.state == wanted for s in slaves):
                    break
                if time.monotonic() > deadline:
                    found = ", ".join(
                        f"slave {self.slaves.index(s) + 1}: {state_text(s.state)} "
                        f"({al_status_text(s.al_status)})"
                        for s in slaves
                    )
                    raise DriveSetupError(f"EtherCAT {self.name}: not {STATE_NAMES[wanted]} "
                                          f"after {timeout_us / 1e6:g} s ({found})")  # fmt: skip
                time.sleep(self.period_s)

    def close(self) -> None:
        """Every pair still open: torque off (one last frame carries it), then the slaves
        to PRE-OP (outputs no longer valid: the drives take the torque off themselves),
        then the interface closed."""
        if self.closed:
            return
        try:
            for pair in self.pairs:
                pair.closed = True
                pair.disable()
                for d in pair.drives:
                    d.controlword = _CW_DISABLE_VOLTAGE
                    self.slaves[d.node_id - 1].output = _pack_out(_CW_DISABLE_VOLTAGE, 0)
            self.master.send_processdata()
            self.master.receive_processdata(self.rx_timeout_us)
            self.master.state = PRE_OP
            self.master.write_state()
            self.master.state_check(PRE_OP, 500_000)
        finally:
            self.closed = True
            self.master.close()


class EthercatDrives:
    """Two EPOS3 EtherCAT slaves of one cart on an :class:`EthercatBus` (set up already)."""

    def __init__(
        self,
        bus: EthercatBus,
        positions: tuple[int, int],
        units: Units,
        follow_grace_cycles: int = 3,
    ) -> None:
        self.ecbus = bus
        self.units = units
        self.period_s = bus.period_s
        self.drives = (SlaveStatus(positions[0]), SlaveStatus(positions[1]))
        self._slaves = tuple(bus.slaves[p - 1] for p in positions)
        self._slots = tuple(zip(self.drives, self._slaves, strict=True))
        self._torque_divisor = units.rated_torque_nm
        self.fault: str | None = None
        self.fault_kind: str | None = None
        self.needs_setup = False
        self.follow_grace_cycles = follow_grace_cycles
        self.setups: Sequence[EcatSetup] = ()
        self.closed = False
        self._seen = [False, False]
        self._feedback = Feedback(0.0, 0, 0, False)
        bus.add(self)

    # -- the bus's, seen from the pair ------------------------------------------------------

    @property
    def anomalies(self) -> Counter[str]:
        return self.ecbus.anomalies

    @anomalies.setter
    def anomalies(self, value: Counter[str]) -> None:
        self.ecbus.anomalies = value

    @property
    def sync_late(self) -> Callable[[], bool] | None:
        return self.ecbus.sync_late

    @sync_late.setter
    def sync_late(self, value: Callable[[], bool] | None) -> None:
        self.ecbus.sync_late = value

    @property
    def log_offset_s(self) -> float:
        return self.ecbus.log_offset_s

    @log_offset_s.setter
    def log_offset_s(self, value: float) -> None:
        self.ecbus.log_offset_s = value

    @property
    def t_s(self) -> float:
        return self.ecbus.t_s

    @property
    def cycle(self) -> int:
        return self.ecbus.cycle

    @property
    def keeper(self) -> Any:
        return self.ecbus.keeper

    @keeper.setter
    def keeper(self, value: Any) -> None:
        self.ecbus.keeper = value

    def report_anomalies(self) -> dict[str, int]:
        return self.ecbus.report()

    # -- commands (between cycles) ----------------------------------------------------------

    def enable(self) -> bool:
        if self.fault is not None:
            return False
        for d in self.drives:
            d.target = ENABLED
            d.was_enabled = False
        return True

    def disable(self) -> None:
        for d in self.drives:
            d.target = cia402.State.SWITCH_ON_DISABLED

    def quick_stop(self) -> None:
        for d in self.drives:
            d.target = cia402.State.QUICK_STOP_ACTIVE

    def reset(self) -> None:
        """Clear the fault; slaves out of OP back to OP (AL error acknowledged); the CiA
        402 fault reset goes out in the cycle's controlword until they leave FAULT."""
        bus = self.ecbus
        bus.master.read_state()
        out = [s for s in self._slaves if s.state != OP]
        if out:
            bus.to_op(out)
        self.fault = None
        self.fault_kind = None
        for d, s in self._slots:
            d.nmt_state, d.al_status_code = s.state, s.al_status
        self.disable()

    def resetup(self) -> None:
        """The slaves to PRE-OP, their whole CoE set-up again (``reconfig``: SOEM runs the
        PRE-OP → SAFE-OP hook), the SM watchdog again, then OP. The fault stays latched
        until ``reset``; ``needs_setup`` is cleared. Raises what the set-up raises."""
        if not self.setups:
            raise DriveSetupError("resetup: this pair was opened without its set-up")
        bus = self.ecbus
        self.disable()
        for d, s in self._slots:
            s.output = _pack_out(_CW_DISABLE_VOLTAGE, 0)
            d.controlword = _CW_DISABLE_VOLTAGE
        for s, setup in zip(self._slaves, self.setups, strict=True):
            s.state = PRE_OP
            s.write_state()
            if s.state_check(PRE_OP, 2_000_000) != PRE_OP:
                raise DriveSetupError(f"resetup: EtherCAT slave {setup.position}: not PRE-OP "
                                      f"({state_text(s.state)})")  # fmt: skip
            configure_slave(s, setup)
            configure_watchdog(s, setup.position, setup.watchdog_ms)
        bus.to_op(list(self._slaves))
        self.needs_setup = False
        for d in self.drives:
            d.rebooted = False

    def _latch(self, reason: str, kind: str = "drive") -> None:
        if self.fault is None:
            self.fault = reason
            self.fault_kind = kind
        self.disable()

    @property
    def enabled(self) -> bool:
        follows = SW_FOLLOWS if self.follow_grace_cycles else 0
        return all(d.state == ENABLED and d.statusword & follows == follows for d in self.drives)

    # -- the cycle --------------------------------------------------------------------------

    def sync(self, t_s: float) -> Feedback:
        bus = self.ecbus
        bus.start_cycle(t_s)
        bus.gather()
        return self._feedback

    def feedback(self) -> Feedback:
        return self._feedback

    def _input(self, d: SlaveStatus, data: bytes) -> None:
        if len(data) != _IN_SIZE:
            self.ecbus.anomalies["input_length"] += 1
            return
        status, counts, actual = _unpack_in(data)
        state = _STATE_OF_BITS[status & 0x7F]
        if state is _UNKNOWN:
            self.ecbus.anomalies["impossible_statusword"] += 1
            return
        d.statusword, d.state, d.counts, d.actual = status, state, counts, actual
        if state is ENABLED:
            d.was_enabled = True
            grace = self.follow_grace_cycles
            if grace and not status & SW_FOLLOWS:
                d.not_following += 1
                if d.not_following > grace and d.target is ENABLED:
                    self._latch(f"EtherCAT slave {d.node_id}: Operation enabled but not "
                                f"following the torque target (statusword 0x{status:04X}, "
                                f"bit 12 clear for {d.not_following} cycles)")  # fmt: skip
            else:
                d.not_following = 0
        elif d.was_enabled and d.target == ENABLED:
            code = d.emcy[-1][1] if d.emcy else 0
            self._latch(f"EtherCAT slave {d.node_id}: left Operation enabled for "
                        f"{state.name} (last EMCY 0x{code:04X})")  # fmt: skip

    def _end_cycle(self, ok: bool) -> None:
        a, b = self.drives
        self._feedback = _feedback_of(
            Feedback, (self.ecbus.cycle_t_s, a.counts, b.counts, ok, math.nan, self.fault)
        )

    def _emcy(self, d: SlaveStatus, code: int, register: int) -> None:
        d.emcy.append((self.ecbus.t_s, code, register))
        self.ecbus.anomalies["emcy"] += 1
        if code != 0 and d.target == ENABLED:
            self._latch(f"EtherCAT slave {d.node_id}: EMCY 0x{code:04X} (error register "
                        f"0x{register:02X})", "emcy")  # fmt: skip

    def command(self, tau_a_nm: float, tau_b_nm: float) -> None:
        """Both slaves' outputs (controlword, torque ‰), carried by the next frame."""
        divisor = self._torque_divisor
        tau = tau_a_nm
        for d, slave in self._slots:
            state = d.state
            if state == d.target:
                cw = _HOLD_BY_STATE[state]
            elif state == _UNKNOWN or (self.fault is not None and state == _FAULT):
                cw = _CW_DISABLE_VOLTAGE
            else:
                cw = cia402.next_controlword(state, d.target, d.controlword)
            d.controlword = cw
            value = 0
            if state == ENABLED and tau == tau:
                v = tau * 1000.0 / divisor
                if v >= INT16_MAX:
                    value = INT16_MAX
                elif v <= -INT16_MAX:
                    value = -INT16_MAX
                elif v >= 0.0:
                    value = _floor(v + 0.5)
                else:
                    value = -_floor(-v + 0.5)
            slave.output = _pack_out(cw, value)
            tau = tau_b_nm

    def close(self) -> None:
        """Torque off on both slaves (the next frame, or the bus's close, carries it)."""
        if self.closed:
            return
        self.closed = True
        self.disable()
        for d, slave in self._slots:
            d.controlword = _CW_DISABLE_VOLTAGE
            slave.output = _pack_out(_CW_DISABLE_VOLTAGE, 0)
        if all(p.closed for p in self.ecbus.pairs):
            self.ecbus.close()


EthercatHold = BusHold
"""The start-up keeper's cycle for a whole EtherCAT bus (the same as a CAN bus's)."""


def open_chain(
    ifname: str,
    pair_setups: Sequence[Sequence[EcatSetup]],
    period_s: float,
    rx_timeout_s: float,
    progress: Callable[[str], None] | None = None,
) -> EthercatBus:
    """Open ``ifname``, find and check the slaves, set each up in PRE-OP (SOEM's hook
    during ``config_map``), the SM watchdogs, then SAFE-OP and OP. The bus, no pairs yet."""
    try:
        import pysoem
    except ImportError as exc:  # the optional extra
        raise DriveSetupError(
            f"drives.bus ethercat needs pysoem: pip install 'dmcd[ethercat]' ({exc})"
        ) from exc

    def say(text: str) -> None:
        if progress is not None:
            progress(text)

    setups = {s.position: s for pair in pair_setups for s in pair}
    master = pysoem.Master()
    try:
        master.open(ifname)
    except (ConnectionError, OSError) as exc:
        raise DriveSetupError(
            f"drives.channel {ifname!r}: cannot open the interface for EtherCAT: {exc} "
            "(it must exist and be up; root, or CAP_NET_RAW and CAP_NET_ADMIN)"
        ) from exc
    try:
        say(f"EtherCAT {ifname}: config_init")
        found = master.config_init()
        if found <= 0:
            raise DriveSetupError(f"EtherCAT {ifname}: no slave answers (config_init "
                                  f"returned {found}: no frame came back)")  # fmt: skip
        slaves = list(master.slaves)
        check_chain(slaves, setups)
        errors: list[BaseException] = []

        def hook(setup: EcatSetup) -> Callable[[Any], None]:
            def run(slave: Any) -> None:
                say(f"EtherCAT slave {setup.position}: CoE set-up in PRE-OP")
                try:
                    configure_slave(slave, setup)
                except BaseException as exc:  # SOEM's C caller: keep it, raise after
                    errors.append(exc)
                    raise

            return run

        for position, setup in setups.items():
            slave = slaves[position - 1]
            master.sdo_read_timeout = master.sdo_write_timeout = round(setup.sdo_timeout_s * 1e6)
            slave.setup_func = hook(setup)
        say(f"EtherCAT {ifname}: config_map")
        try:
            master.config_map()
        except Exception as exc:
            if errors:
                raise errors[0] from exc
            raise DriveSetupError(f"EtherCAT {ifname}: config_map: {exc!r}") from exc
        if errors:
            raise errors[0]
        for position, setup in setups.items():
            ms = configure_watchdog(slaves[position - 1], position, setup.watchdog_ms)
            say(f"EtherCAT slave {position}: SM watchdog {ms:g} ms")
        if master.state_check(SAFE_OP, 2_000_000) != SAFE_OP:
            master.read_state()
            found_states = ", ".join(f"slave {i}: {state_text(s.state)} "
                                     f"({al_status_text(s.al_status)})"
                                     for i, s in enumerate(slaves, start=1))  # fmt: skip
            raise DriveSetupError(f"EtherCAT {ifname}: not SAFE-OP ({found_states})")
        bus = EthercatBus(master, period_s, rx_timeout_s, f"ethercat {ifname}")
        for s in slaves:  # zero torque, voltage disabled, before the outputs are valid
            s.output = _pack_out(_CW_DISABLE_VOLTAGE, 0)
        say(f"EtherCAT {ifname}: OP")
        bus.to_op([slaves[p - 1] for p in setups])
        return bus
    except BaseException:
        master.close()
        raise
