"""The simulated drive pairs of one CAN channel behind ONE bus end (the embedded machine).

With one bus end per ``SimulatedCart``, every frame on a channel shared by n pairs was
copied n times (plus once for the master) and taken off n queues. Here the pairs share one
end: a frame of the master is copied once for all of them, and a frame a pair sends is
copied for the master alone.

What each pair receives is exactly what its own end would have given it, frame for frame
and in the same order, so that every counter, every state and the frames the master sees
are the same (tests/test_sim_channel.py runs both side by side):

- the pairs run in turn in each ``pump``, as the pumps of their own ends did: each takes,
  in arrival order, every frame it has not taken yet, then the next pair;
- a frame a pair sends reaches the master directly and the other pairs through the
  channel's end: the frame is queued there behind what is already waiting (a small
  record, no copy), so each other pair takes it where its own end would have queued it:
  in this pump if that pair's turn comes later, in the next one otherwise.

A pair's ``pump``, ``between_cycles``, ``start_thread`` and ``stop_thread`` are the
channel's: they serve every pair on it.
"""

from __future__ import annotations

import functools
import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from dmcd.sim.bus import start_pump, stop_pump
from dmcd.sim.virtual import LeanVirtualBus, put_unbounded

if TYPE_CHECKING:
    from dmcd.sim.cart import SimulatedCart

logger = logging.getLogger(__name__)

THREAD_POLL_S = 0.005
"""recv timeout of the background pump (s): how fast ``stop_thread`` is noticed."""


class _Relayed(can.Message):
    """On the channel's end: ``frame``, sent by the pair ``sender`` (which does not take
    it). A record of the channel's own, read by nothing but the channel: it carries none
    of a Message's fields."""

    __slots__ = ("frame", "sender")

    frame: can.Message
    sender: int


_new_relayed = _Relayed.__new__


class SimulatedChannel:
    """Every ``SimulatedCart`` of one channel, on the one bus end ``bus`` (the caller's:
    ``close`` does not shut it down). A cart joins by ``SimulatedCart(channel.bus, ...,
    channel=channel)``; the pairs run in the order they joined."""

    def __init__(self, bus: LeanVirtualBus) -> None:
        if not isinstance(bus, LeanVirtualBus):
            raise TypeError(f"a channel's bus end must be a LeanVirtualBus, got {bus!r}")
        self.bus = bus
        self.carts: list[SimulatedCart] = []
        self._arrived: list[can.Message] = []  # taken from the end, not yet by every pair
        self._taken: list[int] = []  # per pair: how many of ``_arrived`` it has taken
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def join(self, cart: SimulatedCart) -> None:
        """``cart`` (under construction, on ``self.bus``) is the channel's next pair."""
        if cart.bus is not self.bus:
            raise ValueError("a cart on a channel must be on the channel's bus end")
        index = len(self.carts)
        self.carts.append(cart)
        # what arrived before it is not its (its end would not have existed yet)
        self.bus.drain(self._arrived)
        self._taken.append(len(self._arrived))
        cart.network.sent = functools.partial(self._sent, index)

    def _sent(self, sender: int, msg: can.Message) -> None:
        """Pair ``sender`` sends ``msg``: queued on the end for the other pairs."""
        if len(self.carts) < 2:
            return
        relayed: _Relayed = _new_relayed(_Relayed)
        # the very frame the master takes: the pairs read its identifier, flags and data
        # only, which the master never changes
        relayed.frame = msg
        relayed.sender = sender
        q = self.bus.queue
        if not q.queue:  # nothing came since the last drain: it is the latest arrival
            self._arrived.append(relayed)
        elif not put_unbounded(q, relayed):
            q.put(relayed)

    # ------------------------------------------------------------------ pumping

    def pump(self) -> int:
        """Every pair takes every frame waiting for it, in this thread; returns how many
        frames came off the bus end (the master's and the pairs' own)."""
        if self._thread is not None:
            raise RuntimeError("pump() while the background pump runs: call stop_thread()")
        return self._serve(None)

    def between_cycles(self) -> int:
        """The master is about to send its next SYNC (lockstep): each pair in turn takes
        what is waiting for it, then its late TPDOs that are due go out
        (``SimulatedCart.between_cycles``)."""
        if self._thread is not None:
            raise RuntimeError("pump() while the background pump runs: call stop_thread()")
        return self._serve(_release_late_tpdos)

    def _serve(self, after: Callable[[SimulatedCart], None] | None) -> int:
        arrived = self._arrived
        taken = self._taken
        drain = self.bus.drain
        waiting = self.bus.queue.queue  # the end's queue: what came since the last drain
        n = drain(arrived)
        for i, cart in enumerate(self.carts):
            if waiting:  # came while the pairs before it worked: its too
                n += drain(arrived)
            dispatch = cart._dispatch
            start = taken[i]
            # a copy: what this pair sends meanwhile is appended, and never its own
            for msg in arrived[start:]:
                if type(msg) is _Relayed:
                    if msg.sender != i:
                        dispatch(msg.frame)
                else:
                    dispatch(msg)
            taken[i] = len(arrived)
            if after is not None:
                after(cart)
        # each pair took all there was at its turn, and more came only later: the first
        # pair has taken the least
        done = taken[0] if taken else 0
        if done:
            del arrived[:done]
            self._taken = [t - done for t in taken]
        return n

    def start_thread(self) -> None:
        """Pump in a background thread (for a blocking master, e.g. canopen's SDO client)."""
        self._thread = start_pump(self._run, self._stop, self._thread)

    def _run(self) -> None:
        drain = self.bus.drain
        stop = self._stop
        while not stop.is_set():
            try:
                if drain(self._arrived, THREAD_POLL_S):
                    self._serve(None)
            except can.CanError:
                logger.exception("simulated drives: bus receive failed, pump stops")
                return

    def stop_thread(self) -> None:
        """Stop the background pump (within about ``THREAD_POLL_S``); no-op if not running."""
        if self._thread is not None:
            stop_pump(self._thread, self._stop)
            self._thread = None

    def close(self) -> None:
        """Stop the pump and every pair (the caller shuts the bus end down)."""
        self.stop_thread()
        for cart in self.carts:
            cart.close()


def _release_late_tpdos(cart: SimulatedCart) -> None:
    for drive in cart.drives:
        drive.release_late_tpdos()
