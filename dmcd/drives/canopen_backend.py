"""The CANopen backend of the drive interface: SYNC out, two TPDOs in, two RPDOs out.

One cycle (``sync`` then ``command``) puts exactly one SYNC, one RPDO per drive and the
master's heartbeat at its period on the bus, and takes one TPDO per drive (plus the
drives' heartbeats and any EMCY). The master heartbeat is sent from the cycle, never
from a thread or timer of its own, so that a hung cycle stops it as a dead process does
(``dmcd.drives.startup`` says why, and how start-up keeps it going).

In CST, statusword bit 12 is "drive follows the command value" (CiA 402: set in
Operation enabled while the drive uses the master's target; clear when a local reason,
a halt input or a safety function, keeps it from doing so). A drive in Operation
enabled with bit 12 clear for more than ``follow_grace_cycles`` TPDOs in a row is a
latched drive fault naming it: its torque is not the one commanded, and repeating
torques as for missing feedback would only wind the controller up.

Frames are packed and unpacked with precompiled ``struct`` codecs into preallocated
messages; no canopen object is touched in the cycle. CiA 402 enabling happens here too:
each cycle's controlword is the next step from the decoded statusword towards the wanted
state (``dmcd.drives.cia402``).

In lockstep, ``pump`` (the simulated drives' frame processing) runs right after the SYNC
in the same thread, so a run is bit-for-bit repeatable; on a real bus ``rx_timeout_s``
bounds the wait for the TPDOs.

The drives latch their encoders when the SYNC reaches them, and the core takes that as
the position at the cycle's time k·T. A SYNC that left a period or more after its
deadline (the process stopped or descheduled between its wake-up and the send: a
SIGSTOP, a host stall) latched the cart where it had rolled to meanwhile, tens of periods
later than k·T: its feedback is counted ``late_sync`` and not used (``sync_late``, the
daemon's clock), and the next cycle's counts, on time, cover the whole gap.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import structlog

from dmcd.drives import cia402
from dmcd.drives.epos3 import (
    COB_EMCY,
    COB_HEARTBEAT,
    COB_RPDO1,
    COB_SYNC,
    COB_TPDO1,
    EMCY,
    RPDO1,
    TPDO1,
)
from dmcd.drives.interface import Feedback
from dmcd.drives.startup import StartupKeeper
from dmcd.drives.units import Units

log = structlog.get_logger("dmcd.drives")

HOLD_WORD = {
    cia402.State.OPERATION_ENABLED: cia402.CW_ENABLE_OPERATION,
    cia402.State.SWITCHED_ON: cia402.CW_SWITCH_ON,
    cia402.State.READY_TO_SWITCH_ON: cia402.CW_SHUTDOWN,
    cia402.State.SWITCH_ON_DISABLED: cia402.CW_DISABLE_VOLTAGE,
    cia402.State.QUICK_STOP_ACTIVE: cia402.CW_QUICK_STOP,
}
"""The controlword that keeps a drive in a state it has reached."""
ENABLED = cia402.State.OPERATION_ENABLED
SW_FOLLOWS = 0x1000  # statusword bit 12 in CST: the drive follows the command value

# SocketCAN error frames (linux/can/error.h): class bits in the CAN id, details in data
CAN_ERR_CRTL = 0x00000004  # controller problems, data[1] says which
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_CRTL_WARNING = 0x04 | 0x08  # RX or TX error warning
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20  # RX or TX error passive


@dataclass
class DriveStatus:
    """What the master knows of one drive, updated from its frames."""

    node_id: int
    statusword: int = 0
    state: cia402.State = cia402.State.UNKNOWN
    counts: int = 0
    actual: int = 0  # torque ‰ or current mA, as mapped
    controlword: int = 0
    target: cia402.State = cia402.State.SWITCH_ON_DISABLED
    nmt_state: int = -1  # last heartbeat byte (0x05 operational, 0x7F pre-op, 0 boot-up)
    emcy: deque[tuple[float, int, int]] = field(default_factory=lambda: deque(maxlen=32))
    tpdo_seen: bool = False
    was_enabled: bool = False  # reached Operation enabled since the last enable request
    heartbeat_cycle: int = 0  # the master's cycle of its last heartbeat (or of the enable)
    rebooted: bool = False  # a boot-up frame came: its set-up (PDO mapping...) is gone
    not_following: int = 0  # TPDOs in a row in Operation enabled with bit 12 clear (CST)


class CanopenDrives:
    """Two EPOS3 drives on one CAN bus, configured already (``dmcd.drives.epos3``)."""

    def __init__(
        self,
        bus: can.BusABC,
        node_ids: tuple[int, int],
        units: Units,
        mode: str,
        period_s: float,
        master_node_id: int,
        master_heartbeat_s: float,
        pump: Callable[[], object] | None = None,
        listener: can.Listener | None = None,
        rx_timeout_s: float = 0.0,
        drive_heartbeat_timeout_s: float = 0.0,
        between: Callable[[], object] | None = None,
        follow_grace_cycles: int = 3,
    ) -> None:
        self.bus = bus
        self.units = units
        self.current_mode = mode == "current"
        self.period_s = period_s
        self.pump = pump
        self.between = between  # lockstep: simulated drives act between two cycles
        # True when the cycle is a period or more past its deadline (the daemon's clock:
        # ``RealTimeClock.behind``); None: never (a lockstep clock)
        self.sync_late: Callable[[], bool] | None = None
        self.listener = listener
        self.rx_timeout_s = rx_timeout_s
        # a drive's heartbeat is lost after this many cycles without one (0: not checked)
        self.heartbeat_timeout_cycles = (
            math.ceil(drive_heartbeat_timeout_s / period_s) if drive_heartbeat_timeout_s else 0
        )
        self.drives = (DriveStatus(node_ids[0]), DriveStatus(node_ids[1]))
        self.tpdo_of = {COB_TPDO1 + n: i for i, n in enumerate(node_ids)}
        self.emcy_of = {COB_EMCY + n: i for i, n in enumerate(node_ids)}
        self.heartbeat_of = {COB_HEARTBEAT + n: i for i, n in enumerate(node_ids)}
        self.sync_msg = can.Message(arbitration_id=COB_SYNC, data=b"", is_extended_id=False)
        self.rpdo_msgs = tuple(
            can.Message(arbitration_id=COB_RPDO1 + n, data=bytearray(RPDO1.size),
                        is_extended_id=False)
            for n in node_ids
        )  # fmt: skip
        self.heartbeat_msg = can.Message(
            arbitration_id=COB_HEARTBEAT + master_node_id, data=b"\x05", is_extended_id=False
        )
        self.heartbeat_every = max(1, round(master_heartbeat_s / period_s))
        self.cycle = 0
        self.t_s = 0.0
        self.log_offset_s = 0.0  # added to the cycle's time in frame timestamps
        self.fault: str | None = None  # latched: a drive left Operation enabled, or an EMCY
        self.fault_kind: str | None = None  # its class: drive, emcy, heartbeat, reboot, bus
        self.bus_off = False  # the controller reported bus-off (or a send failed)
        # sticky until a fresh SDO set-up: the drives' communication set-up is in doubt
        # (a reboot, a heartbeat lost either way, bus-off, a drive left NMT operational)
        self.needs_setup = False
        self.anomalies: Counter[str] = Counter()
        self._reported: Counter[str] = Counter()
        self.frames_in = 0
        self.frames_out = 0
        # CST: bit 12 clear in Operation enabled this many TPDOs in a row is a fault (the
        # first TPDOs after enabling may still have it clear)
        self.follow_grace_cycles = follow_grace_cycles if mode == "cst" else 0
        self.keeper: StartupKeeper | None = None  # start-up hold cycles (real bus only)

    # -- commands from the shell (between cycles) -------------------------------------------

    def enable(self) -> bool:
        """Walk both drives to Operation enabled; refused (False) while a fault is latched."""
        if self.fault is not None:
            return False
        for d in self.drives:
            d.target = cia402.State.OPERATION_ENABLED
            d.was_enabled = False
            d.heartbeat_cycle = self.cycle
        return True

    def disable(self) -> None:
        for d in self.drives:
            d.target = cia402.State.SWITCH_ON_DISABLED

    def quick_stop(self) -> None:
        """CiA 402 quick stop on both drives: the drives take the torque off themselves."""
        for d in self.drives:
            d.target = cia402.State.QUICK_STOP_ACTIVE

    def reset(self) -> None:
        """Clear the latched fault: fault-reset edges go out until the drives leave FAULT."""
        self.fault = None
        self.fault_kind = None
        self.bus_off = False
        for d in self.drives:
            d.heartbeat_cycle = self.cycle
        self.disable()

    def _latch(self, reason: str, kind: str = "drive") -> None:
        """Any drive trouble while enabled ends in both drives disabled, reason kept."""
        if self.fault is None:
            self.fault = reason
            self.fault_kind = kind
        self.disable()

    @property
    def enabled(self) -> bool:
        """Both in Operation enabled and, in CST, following the command value (bit 12)."""
        follows = SW_FOLLOWS if self.follow_grace_cycles else 0
        return all(d.state == ENABLED and d.statusword & follows == follows for d in self.drives)

    def take_over(self) -> None:
        """The cycle starts: the start-up hold cycles stop (``dmcd.drives.startup``); a
        keeper that ended early (the bus failed under it) is a latched bus fault."""
        keeper = self.keeper
        if keeper is None:
            return
        keeper.stop()
        self.keeper = None
        if keeper.error is not None:
            self.needs_setup = True
            self._latch(f"start-up hold cycles failed: {keeper.error!r}", "bus")

    # -- the cycle --------------------------------------------------------------------------

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = self.t_s
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:  # bus-off, a full TX queue, the link gone
            self.anomalies["send_failed"] += 1
            if not self.bus_off:
                self.bus_off = self.needs_setup = True
                self._latch(f"CAN send failed: {exc}", "bus")
            return
        self.frames_out += 1
        if self.listener is not None:
            self.listener.on_message_received(
                can.Message(timestamp=self.t_s, arbitration_id=msg.arbitration_id,
                            data=bytes(msg.data), is_extended_id=False, is_rx=False,
                            check=False)
            )  # fmt: skip

    def sync(self, t_s: float) -> Feedback:
        """Send SYNC (and the master heartbeat when due); collect both TPDOs."""
        if self.keeper is not None and self.keeper.thread is not threading.current_thread():
            self.take_over()
        self.t_s = t_s + self.log_offset_s
        a, b = self.drives
        a.tpdo_seen = b.tpdo_seen = False
        recv = self.bus.recv
        if self.between is not None:
            self.between()
        while (msg := recv(0.0)) is not None:  # what came after the last cycle's deadline
            self._receive(msg)
        # a TPDO here answers an earlier SYNC: its state counts, its counts are not fresh
        if a.tpdo_seen or b.tpdo_seen:
            self.anomalies["late_tpdo"] += a.tpdo_seen + b.tpdo_seen
        self._send(self.sync_msg)
        # sent a period or more after the deadline (the process stopped between its wake-up
        # and here, or in the send): the drives latch the encoders where the cart is now,
        # not at t_s. Not this cycle's measurement: the next cycle's covers the whole gap
        late = self.sync_late is not None and self.sync_late()
        if self.cycle % self.heartbeat_every == 0:
            self._send(self.heartbeat_msg)
        self.cycle += 1
        if self.pump is not None:
            self.pump()
        a.tpdo_seen = b.tpdo_seen = False
        if self.rx_timeout_s > 0.0:  # a real bus: wait for both TPDOs, up to the deadline
            deadline = time.monotonic() + self.rx_timeout_s
            while not (a.tpdo_seen and b.tpdo_seen):
                remaining = deadline - time.monotonic()
                msg = recv(remaining) if remaining > 0.0 else None
                if msg is None:
                    break
                self._receive(msg)
        while (msg := recv(0.0)) is not None:  # whatever else is already there
            self._receive(msg)
        ok = a.tpdo_seen and b.tpdo_seen
        if late:
            self.anomalies["late_sync"] += 1
            ok = False
        limit = self.heartbeat_timeout_cycles
        if limit and self.fault is None:
            for d in self.drives:
                if d.target is ENABLED and self.cycle - d.heartbeat_cycle > limit:
                    self.needs_setup = True
                    self._latch(f"node {d.node_id}: heartbeat lost (none for "
                                f"{(self.cycle - d.heartbeat_cycle) * self.period_s * 1e3:.0f} ms)",
                                "heartbeat")  # fmt: skip
        return Feedback(t_s, a.counts, b.counts, ok, fault=self.fault)

    def _receive(self, msg: can.Message) -> None:
        self.frames_in += 1
        if self.listener is not None:
            msg.timestamp = self.t_s
            self.listener.on_message_received(msg)
        cob = msg.arbitration_id
        if msg.is_error_frame:
            self._error_frame(msg)
            return
        if msg.is_remote_frame or msg.is_extended_id:
            self.anomalies["remote_or_extended_frame"] += 1  # legal on a bus, never ours
            return
        data = msg.data
        i = self.tpdo_of.get(cob)
        if i is not None:
            if len(data) != TPDO1.size:
                self.anomalies["tpdo_length"] += 1
                return
            status, counts, actual = TPDO1.unpack_from(data)
            state = cia402.decode(status)
            if state == cia402.State.UNKNOWN:
                self.anomalies["impossible_statusword"] += 1
                return
            d = self.drives[i]
            d.statusword, d.state, d.counts, d.actual = status, state, counts, actual
            d.tpdo_seen = True
            if state == cia402.State.OPERATION_ENABLED:
                d.was_enabled = True
                grace = self.follow_grace_cycles
                if grace and not status & SW_FOLLOWS:
                    d.not_following += 1
                    if d.not_following > grace and d.target is ENABLED:
                        self._latch(f"node {d.node_id}: Operation enabled but not following "
                                    f"the torque target (statusword 0x{status:04X}, bit 12 "
                                    f"clear for {d.not_following} cycles: a halt, a safety "
                                    "function or a local set-point)")  # fmt: skip
                else:
                    d.not_following = 0
            elif d.was_enabled and d.target == cia402.State.OPERATION_ENABLED:
                code = d.emcy[-1][1] if d.emcy else 0
                self._latch(f"node {d.node_id}: left Operation enabled for {state.name} "
                            f"(last EMCY 0x{code:04X})")  # fmt: skip
            return
        i = self.heartbeat_of.get(cob)
        if i is not None:
            if len(data) != 1:
                self.anomalies["heartbeat_length"] += 1
                return
            d = self.drives[i]
            d.nmt_state = data[0]
            d.heartbeat_cycle = self.cycle
            if data[0] == 0x00:  # boot-up: the drive restarted, its set-up is gone
                d.rebooted = self.needs_setup = True
                self._latch(f"node {d.node_id}: rebooted (boot-up frame)", "reboot")
            elif data[0] != 0x05 and d.was_enabled and d.target == cia402.State.OPERATION_ENABLED:
                self.needs_setup = True  # only a set-up brings it back to operational
                self._latch(f"node {d.node_id}: NMT state 0x{data[0]:02X} while enabled")
            return
        i = self.emcy_of.get(cob)
        if i is not None:
            if len(data) != EMCY.size:
                self.anomalies["emcy_length"] += 1
                return
            code, register, _ = EMCY.unpack_from(data)
            d = self.drives[i]
            d.emcy.append((self.t_s, code, register))
            self.anomalies["emcy"] += 1
            if code & 0xFF00 == 0x8100:  # communication (0x8130 heartbeat): reset comm
                self.needs_setup = True
            if code != 0 and d.target == cia402.State.OPERATION_ENABLED:
                self._latch(
                    f"node {d.node_id}: EMCY 0x{code:04X} (error register 0x{register:02X})",
                    "emcy",
                )
            return
        self.anomalies["unexpected_cob_id"] += 1

    def _error_frame(self, msg: can.Message) -> None:
        """SocketCAN error frames (linux/can/error.h): bus-off latches a fault; controller
        warnings and error-passive are counted (the bus still works)."""
        self.anomalies["error_frame"] += 1
        cls = msg.arbitration_id
        if cls & CAN_ERR_BUSOFF:
            self.anomalies["bus_off"] += 1
            self.bus_off = self.needs_setup = True
            self._latch("CAN bus-off (error frame from the controller)", "bus")
        elif cls & CAN_ERR_CRTL and len(msg.data) > 1:
            status = msg.data[1]
            if status & CAN_ERR_CRTL_PASSIVE:
                self.anomalies["error_passive"] += 1
            elif status & CAN_ERR_CRTL_WARNING:
                self.anomalies["error_warning"] += 1

    def command(self, tau_a_nm: float, tau_b_nm: float) -> None:
        """Send both RPDOs: the CiA 402 step towards each target, and the torque."""
        units = self.units
        for d, msg, tau in zip(self.drives, self.rpdo_msgs, (tau_a_nm, tau_b_nm), strict=True):
            state = d.state
            if state == d.target:
                cw = HOLD_WORD.get(state, cia402.CW_DISABLE_VOLTAGE)
            elif state == cia402.State.UNKNOWN or (
                self.fault is not None and state == cia402.State.FAULT
            ):
                cw = cia402.CW_DISABLE_VOLTAGE  # a latched fault is never reset by itself
            else:
                cw = cia402.next_controlword(state, d.target, d.controlword)
            d.controlword = cw
            value = 0
            if state == cia402.State.OPERATION_ENABLED and tau == tau:
                value = (
                    units.torque_to_ma(tau) if self.current_mode else units.torque_to_permille(tau)
                )
            RPDO1.pack_into(msg.data, 0, cw, value)
            self._send(msg)

    def close(self) -> None:
        """Torque off and voltage disabled on both drives, then NMT stop.

        The RPDOs are synchronous: one more SYNC makes them act (and, in lockstep, the
        simulated drives process it) before the NMT stop ends PDO traffic.
        """
        self.take_over()
        self.disable()
        for d, msg in zip(self.drives, self.rpdo_msgs, strict=True):
            d.controlword = cia402.CW_DISABLE_VOLTAGE
            RPDO1.pack_into(msg.data, 0, cia402.CW_DISABLE_VOLTAGE, 0)
            self._send(msg)
        self._send(self.sync_msg)
        if self.pump is not None:
            self.pump()
        for d in self.drives:
            self._send(can.Message(arbitration_id=0x000, data=bytes((0x02, d.node_id)),
                                   is_extended_id=False))  # fmt: skip
        if self.pump is not None:
            self.pump()
        while (last := self.bus.recv(0.0)) is not None:  # the last TPDOs: logged, not used
            if self.listener is not None:
                last.timestamp = self.t_s
                self.listener.on_message_received(last)

    # -- between cycles ---------------------------------------------------------------------

    def report_anomalies(self) -> dict[str, int]:
        """Log the counters that grew since the last report (never from inside a cycle)."""
        grown = {
            k: v - self._reported[k] for k, v in self.anomalies.items() if v > self._reported[k]
        }
        if grown:
            log.warning("bus anomalies", cycle=self.cycle, new=grown, total=dict(self.anomalies))
            self._reported = Counter(self.anomalies)
        return grown
