"""The simulation's clock and its canopen Network: every frame sent is stamped in sim time.

The SYNC is the clock of a lockstep run: the first SYNC is t = 0, each later one advances
simulated time by one period (or by the periods its time source says have passed: a
master that skipped deadlines, ``SimulatedCart``). Frames the simulated drives send
(their own and those of canopen's SDO server) carry that time in ``msg.timestamp``, so
that a log of a lockstep run reads in simulated time (a virtual bus keeps it with
``preserve_timestamps=True``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import can
import canopen

from dmcd.errors import ConfigError
from dmcd.sim.virtual import stamped_frame


class SimClock:
    """Simulated time in whole nanoseconds (no drift): ``ticks`` periods since the start.

    ``syncs`` counts every SYNC the simulation handled (the first one does not advance
    time, so ``ticks == syncs - 1`` after it while every SYNC is one period; periods
    that pass with no SYNC, a stalled or silent master, add ticks only).
    """

    __slots__ = ("period_ns", "period_s", "syncs", "ticks", "time_ns", "time_s")

    def __init__(self, period_s: float) -> None:
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)):
            raise ConfigError(f"period_s must be a number of seconds, got {period_s!r}")
        period_ns = round(float(period_s) * 1e9)
        if not 0.0 < period_s <= 1.0 or abs(period_ns * 1e-9 - period_s) > 1e-15:
            raise ConfigError(
                f"period_s must be a whole number of ns in (0, 1] s, got {period_s!r}"
            )
        self.period_s = float(period_s)
        self.period_ns = period_ns
        self.ticks = 0
        self.syncs = 0
        self.time_ns = 0
        self.time_s = 0.0

    def advance(self) -> None:
        """One period passes (times are products, not sums, so they never drift)."""
        self.ticks += 1
        self.time_ns = self.ticks * self.period_ns
        self.time_s = self.ticks * self.period_s


class SimNetwork(canopen.Network):
    """A canopen Network that is never ``connect()``-ed: no Notifier thread of canopen's.

    Whoever owns it feeds received frames to ``notify``; ``send_message`` (used by
    canopen's SDO server) stamps the frame with simulated time. While ``bus_off`` is set
    (``SimulatedCart.bus_off``) every frame the drives send is dropped and counted in
    ``frames_lost``: the bus is dead.
    """

    def __init__(self, bus: can.BusABC, clock: SimClock) -> None:
        super().__init__(bus)
        self._bus = bus
        # a virtual bus of ours takes the frames made here without a copy
        self._send: Callable[[can.Message], None] = getattr(bus, "send_owned", bus.send)
        self.clock = clock
        self.frames_sent = 0
        self.frames_lost = 0
        self.bus_off = False
        # each frame sent is passed here first (the other pairs behind one bus end:
        # ``dmcd.sim.channel``)
        self.sent: Callable[[can.Message], None] | None = None
        # canopen's LSS master listens for LSS responses; a slave simulation has no use
        # for it, and a frame on that COB-ID should count as unknown.
        self.unsubscribe(self.lss.LSS_RX_COBID)

    def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
        """Send one 11-bit frame stamped with simulated time (the SDO server's path)."""
        self.send_stamped(can_id, bytes(data), remote)

    def send_stamped(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send one 11-bit frame stamped with simulated time (dropped while bus-off)."""
        if self.bus_off:
            self.frames_lost += 1
            return
        self.frames_sent += 1
        msg = stamped_frame(self.clock.time_s, can_id, data, remote)
        sent = self.sent
        if sent is not None:
            sent(msg)
        self._send(msg)

    def send_frame(self, msg: can.Message) -> None:
        """Send ``msg`` as it is (an error frame: sent while the bus is off too)."""
        sent = self.sent
        if sent is not None:
            sent(msg)
        self._bus.send(msg)


def start_pump(run: Callable[[], None], stop: threading.Event, running: threading.Thread | None
               ) -> threading.Thread:  # fmt: skip
    """``run`` started in a background thread (the pump of simulated drives), ``stop`` clear."""
    if running is not None:
        raise RuntimeError("the background pump is already running")
    stop.clear()
    thread = threading.Thread(target=run, name="dmcd-sim-pump", daemon=True)
    thread.start()
    return thread


def stop_pump(thread: threading.Thread, stop: threading.Event) -> None:
    """Stop a pump that ``start_pump`` started: it notices ``stop`` within its poll."""
    stop.set()
    thread.join(timeout=2.0)
    if thread.is_alive():
        raise RuntimeError("the background pump did not stop within 2 s")
