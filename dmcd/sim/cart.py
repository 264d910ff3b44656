"""Two simulated EPOS3 drives sharing one plant, on one python-can bus.

Timing, per SYNC (the clock of the simulation; the first SYNC is t = 0 and steps
nothing, each later one advances simulated time by one period):

1. the plant steps once over the period that just ended, with the torques that were
   active since the previous SYNC (both drives');
2. each drive latches its motor's encoder and speed, checks its heartbeat consumer and
   quick stop, sends its due synchronous TPDOs (if operational) and its heartbeat;
3. each operational drive applies the synchronous RPDOs received since the last SYNC:
   controlword → CiA 402 transition, target → the torque active until the next SYNC.

So a torque written after SYNC k acts on the plant over [t_{k+1}, t_{k+2}], exactly as
``dmcd.drives.direct.DirectDrives`` with ``delay_cycles=1``. An RPDO of type 254/255
applies at once: it acts over the period in which it arrived (like ``delay_cycles=0``).
Time advances only on a SYNC that some drive sees in NMT pre-operational or operational.
"""

from __future__ import annotations

import logging
import math
import threading

import can

from dmcd.errors import ConfigError
from dmcd.plant import Cart, CartParams
from dmcd.sim.bus import SimClock, SimNetwork
from dmcd.sim.config import NMT_OPERATIONAL, NMT_PRE_OPERATIONAL, SimDriveConfig
from dmcd.sim.epos3 import SimulatedEpos3

logger = logging.getLogger(__name__)

THREAD_POLL_S = 0.005
"""recv timeout of the background pump (s): how fast ``stop_thread`` is noticed."""


class SimulatedCart:
    """The plant and two ``SimulatedEpos3`` (motor a, motor b) on ONE python-can bus.

    The bus belongs to the caller (``close`` does not shut it down). Frames the drives
    send are stamped with simulated time; a virtual bus keeps the stamp only when it was
    made with ``preserve_timestamps=True``. Counters (never exceptions) for what the
    simulation refuses: ``unknown_frames`` (no one listens on that COB-ID),
    ``ignored_frames`` (remote, error or 29-bit frames), ``malformed_frames`` (wrong
    length: SYNC, NMT; the drives count their own), ``handler_errors``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        params: CartParams,
        x0_m: float,
        period_s: float,
        node_ids: tuple[int, int] = (1, 2),
        config: SimDriveConfig = SimDriveConfig(),  # noqa: B008 - frozen, shared safely
    ) -> None:
        if (len(node_ids) != 2 or node_ids[0] == node_ids[1]
                or not all(type(n) is int and 1 <= n <= 127 for n in node_ids)):  # fmt: skip
            raise ConfigError(f"node_ids must be two distinct ids in 1..127, got {node_ids!r}")
        self.bus = bus
        self.cart = Cart(params, x0_m)
        self.clock = SimClock(period_s)
        self.network = SimNetwork(bus, self.clock)
        self.frames_received = 0
        self.unknown_frames = 0
        self.ignored_frames = 0
        self.malformed_frames = 0
        self.handler_errors = 0
        self.ignored_syncs = 0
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
                on_sync_cob_change=self._resubscribe_sync,
            )
            for node_id in node_ids
        )  # fmt: skip
        self.network.subscribe(0, self._on_nmt)
        self._ready = True
        self._resubscribe_sync()
        counts = self.cart.encoder_counts()
        for drive, c in zip(self.drives, counts, strict=True):
            drive.position_counts = c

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
        if self._started:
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
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.ignored_frames += 1
            return
        cob = msg.arbitration_id
        network = self.network
        if cob not in network.subscribers:
            self.unknown_frames += 1
            return
        try:
            network.notify(cob, msg.data, msg.timestamp)
        except Exception:  # a frame must never stop the simulation; count and log it
            self.handler_errors += 1
            logger.exception("simulated drives: handler failed on COB-ID 0x%03X", cob)

    # ------------------------------------------------------------------ pumping

    def handle(self, msg: can.Message) -> None:
        """Process one received frame now (a caller that reads the bus itself)."""
        self._dispatch(msg)

    def idle_tick(self) -> None:
        """One period passes without a SYNC: the master has gone silent. As real drives
        with clocks of their own, the plant moves on under the active torques and the
        drives supervise their heartbeat consumers (no TPDO: nothing asked for one)."""
        if not self._started:
            return
        a, b = self.drives
        cart = self.cart
        self.clock.advance()
        cart.step(a.torque_nm, b.torque_nm, self.clock.period_s)
        counts_a, counts_b = cart.encoder_counts()
        a.latch_and_transmit(-1, counts_a, cart.w_a_m_s)
        b.latch_and_transmit(-1, counts_b, cart.w_b_m_s)

    def pump(self) -> int:
        """Process every frame waiting on the bus, in this thread; returns how many."""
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
        """Pump in a background thread (for a blocking master, e.g. canopen's SDO client)."""
        if self._thread is not None:
            raise RuntimeError("the background pump is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="dmcd-sim-pump", daemon=True)
        self._thread.start()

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
        """Stop the background pump (within about ``THREAD_POLL_S``); no-op if not running."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout=2.0)
        if thread.is_alive():
            raise RuntimeError("the background pump did not stop within 2 s")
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
