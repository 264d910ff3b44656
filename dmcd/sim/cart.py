"""Two simulated EPOS3 drives sharing one plant, on one python-can bus.

Timing, per SYNC (the clock of the simulation; the first SYNC is t = 0 and steps
nothing, each later one advances simulated time by the periods that have passed: one,
unless a ``time_source`` says more, see below):

1. the plant steps over the periods that just ended, once per period, with the torques
   that were active since the previous SYNC (both drives'); in all but the last of
   them the drives also supervise (heartbeat consumers, quick stop) and send their
   heartbeats, as real drives with clocks of their own do while the master is silent;
2. each drive latches its motor's encoder and speed, checks its heartbeat consumer and
   quick stop, sends its due synchronous TPDOs (if operational) and its heartbeat;
3. each operational drive applies the synchronous RPDOs received since the last SYNC:
   controlword → CiA 402 transition, target → the torque active until the next SYNC.

So a torque written after SYNC k acts on the plant over [t_{k+1}, t_{k+2}], exactly as
``dmcd.drives.direct.DirectDrives`` with ``delay_cycles=1``. An RPDO of type 254/255
applies at once: it acts over the period in which it arrived (like ``delay_cycles=0``).
Time advances only on a SYNC that some drive sees in NMT pre-operational or operational
(or, while the bus is off, on every SYNC the master sends: see ``bus_off``).

Elapsed time. Without a ``time_source`` every SYNC is one period (lockstep tests that
step the drives themselves). With one (a function returning seconds on any steady time
base), a SYNC advances by round((now − now at the first SYNC)/T) − ticks periods, ≥ 0:
a master that stalled and skipped deadlines finds the cart where real drives would have
let it roll under the last torques. Two sources:

- the master's cycle time, in the embedded simulation (same process, virtual bus):
  ``open_backend`` sets ``time_source`` to the ``CanopenDrives`` cycle time, t = k·T
  (jumping when deadlines were skipped), so lockstep runs stay exact and repeatable;
- the wall clock, in a process of its own (``dmcd sim-drives``):
  ``time_source=time.monotonic`` (:data:`WALL_CLOCK`), or the kernel's receive stamp of
  each SYNC (``dmcd sim-drives``, with ``wall_clock_syncs``: whole periods by floor, at
  least one per SYNC, since each is a deadline of the master's sent 0..T after it). Call
  ``idle_tick`` when no SYNC came for a while: it catches up to now the same way.

Several pairs on one bus: one ``SimulatedCart`` per pair, each on its own python-can bus
object on the same (virtual) channel, each answering only its own nodes; the other
pairs' frames (and the master's heartbeat) are counted ``foreign_frames``, not unknown.
Every SYNC on the channel reaches each of them, and each steps its own plant once.

Bus faults (python-can's virtual bus has none of its own): ``inject_error_frame`` puts
one error frame on the bus as Linux SocketCAN delivers it to the master, and
``bus_off`` / ``bus_on`` kill and revive the bus. Drive faults are per drive:
``sim.drives[i].faults`` (``dmcd.sim.config.Faults``), ``raise_fault``, ``reboot``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import can

from dmcd.errors import ConfigError
from dmcd.plant import Cart, CartParams
from dmcd.sim.bus import SimClock, SimNetwork, start_pump, stop_pump
from dmcd.sim.channel import SimulatedChannel
from dmcd.sim.config import NMT_OPERATIONAL, NMT_PRE_OPERATIONAL, SimDriveConfig
from dmcd.sim.epos3 import SimulatedEpos3

logger = logging.getLogger(__name__)

# Linux SocketCAN error frames, include/uapi/linux/can/error.h: the error class goes in
# the CAN id (python-can: ``arbitration_id``, ``is_error_frame=True``, the kernel's
# CAN_ERR_FLAG 0x20000000 stripped, ``is_extended_id`` False) and the details in the
# CAN_ERR_DLC = 8 data bytes.
CAN_ERR_CRTL = 0x00000004  # controller problems, data[1]
CAN_ERR_BUSOFF = 0x00000040  # bus off
CAN_ERR_RESTARTED = 0x00000100  # controller restarted (after bus-off)
CAN_ERR_CNT = 0x00000200  # TX error counter in data[6], RX error counter in data[7]
CAN_ERR_CRTL_RX_WARNING = 0x04  # data[1]: reached warning level for RX errors (>= 96)
CAN_ERR_CRTL_TX_WARNING = 0x08  # data[1]: reached warning level for TX errors (>= 96)
CAN_ERR_CRTL_RX_PASSIVE = 0x10  # data[1]: reached error passive status RX (> 127)
CAN_ERR_CRTL_TX_PASSIVE = 0x20  # data[1]: reached error passive status TX (> 127)
CAN_ERR_CRTL_ACTIVE = 0x40  # data[1]: recovered to error active state
ERROR_FRAME_KINDS = ("bus_off", "error_passive", "error_warning", "error_active", "restarted")
_DEFAULT_TX_ERRORS = {"error_passive": 128, "error_warning": 96}

_NODE_FUNCTIONS = frozenset((0x1, *range(0x3, 0xD), 0xE))
"""CiA 301 predefined connection set: the function codes (COB-ID >> 7) whose low 7 bits
are a node id (EMCY, TPDO/RPDO 1–4, SDO both ways, heartbeat). Such a frame for a node
that is not one of ours is normal traffic of a shared bus, not an unknown frame."""

TimeSource = Callable[[], float]
"""Seconds on a steady time base; only differences count (quantised to periods)."""
WALL_CLOCK: TimeSource = time.monotonic
"""The time source for drives in a process of their own."""

THREAD_POLL_S = 0.005
"""recv timeout of the background pump (s): how fast ``stop_thread`` is noticed."""


class SimulatedCart:
    """The plant and two ``SimulatedEpos3`` (motor a, motor b) on ONE python-can bus.

    The bus belongs to the caller (``close`` does not shut it down). Frames the drives
    send are stamped with simulated time; a virtual bus keeps the stamp only when it was
    made with ``preserve_timestamps=True``. Counters (never exceptions) for what the
    simulation refuses: ``unknown_frames`` (no one listens on that COB-ID, and it is not
    another node's: those, the other pairs' traffic on a shared bus, are
    ``foreign_frames``),
    ``ignored_frames`` (remote, error or 29-bit frames), ``malformed_frames`` (wrong
    length: SYNC, NMT; the drives count their own), ``handler_errors``, ``lost_frames``
    (arrived while the bus was off). ``mirrored`` per motor: mounted mirror-wise, its
    positive rotation moving the cart the negative way (see ``SimulatedEpos3``).
    """

    def __init__(
        self,
        bus: can.BusABC,
        params: CartParams,
        x0_m: float,
        period_s: float,
        node_ids: tuple[int, int] = (1, 2),
        config: SimDriveConfig = SimDriveConfig(),  # noqa: B008 - frozen, shared safely
        time_source: TimeSource | None = None,
        mirrored: tuple[bool, bool] = (False, False),
        channel: SimulatedChannel | None = None,
    ) -> None:
        if (len(node_ids) != 2 or node_ids[0] == node_ids[1]
                or not all(type(n) is int and 1 <= n <= 127 for n in node_ids)):  # fmt: skip
            raise ConfigError(f"node_ids must be two distinct ids in 1..127, got {node_ids!r}")
        self.bus = bus
        self.cart = Cart(params, x0_m)
        self.clock = SimClock(period_s)
        self.network = SimNetwork(bus, self.clock)
        self.channel = channel  # the pairs behind the same bus end, if any
        if channel is not None:
            channel.join(self)  # before the drives boot: the others see their boot-ups
        self.frames_received = 0
        self.unknown_frames = 0
        self.foreign_frames = 0  # for another node (another pair, the master's heartbeat)
        self._node_ids = frozenset(node_ids)
        self.ignored_frames = 0
        self.malformed_frames = 0
        self.handler_errors = 0
        self.ignored_syncs = 0
        self.lost_frames = 0  # received while the bus was off: never seen by a drive
        self.time_source: TimeSource | None = time_source  # None: one period per SYNC
        self._t0_s: float | None = None  # the source's time at tick 0
        # SYNCs stamped by the wall clock (a master in another process): each is a
        # deadline of its own (the master skips deadlines, never sends two for one), sent
        # 0..T after it. Rounding against the first SYNC's stamp read a SYNC sent less late
        # than that one as a period early, then the next as two: the same encoder counts
        # latched twice, then a double step (v̂ glitches, torque chatter). So: whole
        # periods by floor, and at least one per SYNC
        self.wall_clock_syncs = False
        self.skipped_periods = 0  # periods that passed with no SYNC (stalls of the master)
        self._started = False
        self._sync_cobs: tuple[int, ...] = ()
        self._ready = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        rpm_per_m_s = params.force_per_torque_n_per_nm * 60.0 / (2.0 * math.pi)
        pulses = params.encoder_counts_per_turn // 4
        self.drives: tuple[SimulatedEpos3, SimulatedEpos3] = tuple(  # type: ignore[assignment]
            SimulatedEpos3(
                node_id, self.network, self.clock, config,
                encoder_pulses_per_turn=pulses, rpm_per_m_s=rpm_per_m_s,
                on_sync_cob_change=self._resubscribe_sync, mirrored=mirror,
            )
            for node_id, mirror in zip(node_ids, mirrored, strict=True)
        )  # fmt: skip
        self.network.subscribe(0, self._on_nmt)
        self._ready = True
        self._resubscribe_sync()
        counts = self.cart.encoder_counts()
        for drive, c in zip(self.drives, counts, strict=True):
            drive.latch_encoder(c)

    # ------------------------------------------------------------------ dispatch

    def _resubscribe_sync(self) -> None:
        if not self._ready:
            return
        cobs = tuple(sorted({d.sync_cob for d in self.drives if d.sync_cob is not None}))
        if cobs == self._sync_cobs:
            return
        for cob in self._sync_cobs:
            self.network.unsubscribe(cob, self._on_sync)
        for cob in cobs:
            self.network.subscribe(cob, self._on_sync)
        self._sync_cobs = cobs

    def _on_sync(self, cob_id: int, data: bytes | bytearray, timestamp: float) -> None:
        if len(data) > 1:  # SYNC: no data, or the 1-byte counter
            self.malformed_frames += 1
            return
        a, b = self.drives
        active = (NMT_OPERATIONAL, NMT_PRE_OPERATIONAL)
        if a.nmt_state not in active and b.nmt_state not in active:
            self.ignored_syncs += 1
            return
        cart = self.cart
        clock = self.clock
        n = self._periods_due(sync=True)
        if self._started and n:
            if n > 1:
                self._idle(n - 1)  # the master stalled: the drives' own clocks went on
            clock.advance()
            cart.step(a.torque_nm, b.torque_nm, clock.period_s)
        self._started = True
        clock.syncs += 1
        counts_a, counts_b = cart.encoder_counts()
        a.latch_and_transmit(cob_id, counts_a, cart.w_a_m_s)
        b.latch_and_transmit(cob_id, counts_b, cart.w_b_m_s)
        a.apply_sync_rpdos(cob_id)
        b.apply_sync_rpdos(cob_id)

    def _on_nmt(self, cob_id: int, data: bytes | bytearray, timestamp: float) -> None:
        if len(data) != 2:
            self.malformed_frames += 1
            return
        command, node = data[0], data[1]
        for drive in self.drives:
            if (node == 0 or node == drive.node_id) and not drive.nmt_command(command):
                self.malformed_frames += 1

    def _dispatch(self, msg: can.Message) -> None:
        self.frames_received += 1
        if self.network.bus_off:
            self.lost_frames += 1
            if (not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)
                    and msg.arbitration_id in self._sync_cobs and len(msg.data) <= 1):  # fmt: skip
                self.idle_tick()  # the master's SYNC never arrives, but time passes
            return
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.ignored_frames += 1
            return
        cob = msg.arbitration_id
        callbacks = self.network.subscribers.get(cob)
        if callbacks is None:
            if cob & 0x7F not in self._node_ids and cob >> 7 in _NODE_FUNCTIONS and cob & 0x7F:
                self.foreign_frames += 1  # another node's traffic on a shared bus
            else:
                self.unknown_frames += 1
            return
        try:
            # canopen's Network.notify without its NodeScanner (a master's node search)
            data = msg.data
            timestamp = msg.timestamp
            for callback in callbacks:
                callback(cob, data, timestamp)
        except Exception:  # a frame must never stop the simulation; count and log it
            self.handler_errors += 1
            logger.exception("simulated drives: handler failed on COB-ID 0x%03X", cob)

    # ------------------------------------------------------------------ bus faults

    def inject_error_frame(
        self, kind: str, *, tx_errors: int | None = None, rx_errors: int = 0
    ) -> can.Message:
        """Put one error frame on the bus as SocketCAN would deliver it to the master.

        Only the frame: the bus keeps working (``bus_off`` also kills it). On Linux the
        master's own CAN controller reports its error state this way (python-can
        receives error frames by default: it sets CAN_RAW_ERR_FILTER to all classes);
        here the simulation sends it. ``is_error_frame`` True, 11-bit id = the class
        bits, 8 data bytes, stamped with simulated time:

        - ``"bus_off"``: id CAN_ERR_BUSOFF 0x040, data all 0;
        - ``"error_passive"``: id CAN_ERR_CRTL | CAN_ERR_CNT 0x204, data[1]
          CAN_ERR_CRTL_TX_PASSIVE 0x20 (RX_PASSIVE 0x10 if ``rx_errors`` > ``tx_errors``),
          data[6] = ``tx_errors`` (default 128), data[7] = ``rx_errors``;
        - ``"error_warning"``: id 0x204, data[1] CAN_ERR_CRTL_TX_WARNING 0x08 (RX 0x04),
          counters as above (default tx 96);
        - ``"error_active"``: id 0x204, data[1] CAN_ERR_CRTL_ACTIVE 0x40 (recovered);
        - ``"restarted"``: id CAN_ERR_RESTARTED 0x100, data all 0 (the kernel's report
          after ``ip link set can0 type can restart`` or ``restart-ms``).

        Older kernels and some drivers fill data[6]/[7] without CAN_ERR_CNT: a master
        should test the class bits it needs (``arbitration_id & 0x040``, ``& 0x004`` with
        data[1]), not the exact id.
        """
        if kind not in ERROR_FRAME_KINDS:
            raise ValueError(f"error frame kind must be one of {ERROR_FRAME_KINDS}, got {kind!r}")
        tx = _DEFAULT_TX_ERRORS.get(kind, 0) if tx_errors is None else tx_errors
        if not (0 <= tx <= 255 and 0 <= rx_errors <= 255):
            raise ValueError(f"error counters must be in 0..255, got tx {tx}, rx {rx_errors}")
        data = bytearray(8)
        if kind == "bus_off":
            can_id = CAN_ERR_BUSOFF
        elif kind == "restarted":
            can_id = CAN_ERR_RESTARTED
        else:
            can_id = CAN_ERR_CRTL | CAN_ERR_CNT
            rx_side = rx_errors > tx
            if kind == "error_passive":
                data[1] = CAN_ERR_CRTL_RX_PASSIVE if rx_side else CAN_ERR_CRTL_TX_PASSIVE
            elif kind == "error_warning":
                data[1] = CAN_ERR_CRTL_RX_WARNING if rx_side else CAN_ERR_CRTL_TX_WARNING
            else:
                data[1] = CAN_ERR_CRTL_ACTIVE
            data[6], data[7] = tx, rx_errors
        msg = can.Message(
            timestamp=self.clock.time_s, arbitration_id=can_id, is_extended_id=False,
            is_error_frame=True, data=bytes(data),
        )  # fmt: skip
        self.network.send_frame(msg)
        return msg

    @property
    def is_bus_off(self) -> bool:
        """Is the bus dead (between ``bus_off`` and ``bus_on``)?"""
        return self.network.bus_off

    def bus_off(self) -> None:
        """The bus dies: the ``"bus_off"`` error frame goes to the master, then nothing.

        Until ``bus_on``: no drive receives anything (frames are counted in
        ``lost_frames``; an RPDO already received stays pending) and nothing a drive
        sends reaches the bus (counted in ``network.frames_lost``): no TPDO, heartbeat,
        EMCY or SDO answer. The drives run on by their own clocks: each SYNC the master
        sends is taken as one period passing (``idle_tick``), so the plant moves under
        the last torques and the heartbeat consumers time out on the master's missing
        heartbeat and apply 0x6007 (their EMCY 0x8130 is lost too).

        What a real bus-off looks like from the master: SocketCAN delivers an error
        frame with CAN_ERR_BUSOFF (0x040), then nothing is received; the controller
        stays off until restarted (``restart-ms``, or ``ip link set can0 type can
        restart``), and meanwhile ``bus.send`` may fail with ``can.CanOperationError``
        (the transmit queue fills: ENOBUFS). On the virtual bus sends simply vanish.
        The drives' own controllers may go bus-off too (EPOS EMCY 0x81FD, 0x8120 CAN
        passive, docs/canopen.md "EMCY codes"); the sim does not model that.
        """
        self.inject_error_frame("bus_off")
        self.network.bus_off = True

    def bus_on(self) -> None:
        """The bus is back: a ``"restarted"`` error frame (CAN_ERR_RESTARTED 0x100) goes
        to the master, and from then on the drives hear and speak as before (in whatever
        state the bus-off left them: e.g. FAULT after a heartbeat timeout, with fault
        reset blocked until NMT reset communication)."""
        self.network.bus_off = False
        self.inject_error_frame("restarted")

    # ------------------------------------------------------------------ pumping

    def handle(self, msg: can.Message) -> None:
        """Process one received frame now (a caller that reads the bus itself)."""
        self._dispatch(msg)

    def idle_tick(self) -> None:
        """Time passes without a SYNC: the master has gone silent. One period, or with a
        ``time_source`` the periods up to now. As real drives with clocks of their own,
        the plant moves on under the active torques and the drives supervise their
        heartbeat consumers (no TPDO: nothing asked for one)."""
        if not self._started:
            return
        n = self._periods_due(sync=False)
        if n:
            self._idle(n)

    def use_time_source(self, source: TimeSource | None) -> None:
        """From the next SYNC on, time is ``source``'s (None: one period per SYNC); its
        origin is taken at that SYNC, which advances nothing more than it would have."""
        self.time_source = source
        self._t0_s = None

    def _periods_due(self, sync: bool) -> int:
        """The periods to advance now: 1 without a time source; else those elapsed since
        the last advance by the source, whole periods by rounding (0 if none); on the wall
        clock (``wall_clock_syncs``) see there."""
        source = self.time_source
        if source is None:
            return 1
        now = source()
        clock = self.clock
        t0 = self._t0_s
        if t0 is None:  # the origin: now is the present tick (+1 if this SYNC advances)
            ticks = clock.ticks + (1 if self._started else 0)
            self._t0_s = now - ticks * clock.period_s
            return 1 if self._started else 0
        if self.wall_clock_syncs:
            n = math.floor((now - t0) / clock.period_s + 1e-6) - clock.ticks
            return max(n, 1) if sync else max(n, 0)
        n = round((now - t0) / clock.period_s) - clock.ticks
        return n if n > 0 else 0

    def _idle(self, periods: int) -> None:
        """``periods`` periods with no SYNC: plant stepped once per period under the active
        torques, the drives supervising and sending their heartbeats after each."""
        a, b = self.drives
        cart = self.cart
        clock = self.clock
        period = clock.period_s
        self.skipped_periods += periods
        # a plant at a fixed point of its step (at rest, stuck or torque off; no encoder
        # noise) stays there under the same torques: its steps are skipped, exactly, so
        # that a long stall (a daemon stopped with Ctrl-Z) catches up in little time
        noiseless = cart.params.noise_std_counts == 0.0
        fixed: tuple[float, float] | None = None  # the torques the plant is fixed under
        for _ in range(periods):
            clock.advance()
            torques = (a.torque_nm, b.torque_nm)
            if torques == fixed:
                cart.time_s += period
            else:
                before = cart.state() if noiseless else None
                cart.step(torques[0], torques[1], period)
                fixed = torques if before == cart.state() else None
            counts_a, counts_b = cart.encoder_counts()
            a.latch_and_transmit(-1, counts_a, cart.w_a_m_s)
            b.latch_and_transmit(-1, counts_b, cart.w_b_m_s)

    def between_cycles(self) -> int:
        """The master is about to send its next SYNC (lockstep): what is waiting is
        processed, and late TPDOs that are due go out first (``release_late_tpdos``).
        On a channel: the channel's (every pair on it)."""
        if self.channel is not None:
            return self.channel.between_cycles()
        n = self.pump()
        for drive in self.drives:
            drive.release_late_tpdos()
        return n

    def pump(self) -> int:
        """Process every frame waiting on the bus, in this thread; returns how many. On a
        channel: the channel's (every pair on it)."""
        if self.channel is not None:
            return self.channel.pump()
        if self._thread is not None:
            raise RuntimeError("pump() while the background pump runs: call stop_thread()")
        recv = self.bus.recv
        dispatch = self._dispatch
        n = 0
        while True:
            msg = recv(0.0)
            if msg is None:
                return n
            dispatch(msg)
            n += 1

    def start_thread(self) -> None:
        """Pump in a background thread (for a blocking master, e.g. canopen's SDO client).
        On a channel: the channel's (every pair on it)."""
        if self.channel is not None:
            self.channel.start_thread()
            return
        self._thread = start_pump(self._run, self._stop, self._thread)

    def _run(self) -> None:
        recv = self.bus.recv
        stop = self._stop
        while not stop.is_set():
            try:
                msg = recv(THREAD_POLL_S)
            except can.CanError:
                logger.exception("simulated drives: bus receive failed, pump stops")
                return
            if msg is not None:
                self._dispatch(msg)

    def stop_thread(self) -> None:
        """Stop the background pump (within about ``THREAD_POLL_S``); no-op if not running.
        On a channel: the channel's."""
        if self.channel is not None:
            self.channel.stop_thread()
            return
        if self._thread is not None:
            stop_pump(self._thread, self._stop)
            self._thread = None

    def close(self) -> None:
        """Stop the pump and detach from the network (the caller shuts the bus down)."""
        self.stop_thread()
        for drive in self.drives:
            drive.detach()
        self.network.subscribers.clear()

    def __enter__(self) -> SimulatedCart:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
