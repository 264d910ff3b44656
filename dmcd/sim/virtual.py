"""python-can's virtual bus made cheaper per frame, for the embedded simulation.

``VirtualBus`` is python-can's in-process bus: a channel is a list of ``queue.Queue``, one
per bus end, and ``send`` puts a copy of the frame in every other end's queue.
:class:`LeanVirtualBus` keeps that (the same channel registry and queues: it talks to any
python-can virtual bus on the channel) and makes what a frame costs smaller, since in the
embedded simulation it is paid for every frame of every cycle:

- each receiver's copy is made slot by slot (``copy.deepcopy`` took about 7 µs, the
  ``Message`` constructor 1.2, this 0.4): the same fields (timestamp, identifier, flags,
  DLC, a fresh bytearray of the data, the channel, ``is_rx``);
- ``send_owned``: a frame made for that one send (the simulated drives' own) goes to the
  last receiver as it is, without a copy;
- a put into an unbounded ``queue.Queue`` appends under the queue's lock and wakes a
  getter only if one waits (``Queue.put`` takes a Condition round trip for it);
- ``recv(0)`` without filters (every read of the cycle) takes the frame under the queue's
  lock in one call: no ``BusABC.recv`` loop, no ``Queue.get`` timed wait, no per-frame
  ``LOG.log``; any other ``recv`` is python-can's.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

from can import CanOperationError, Message
from can.interfaces.virtual import VirtualBus

_new_message = Message.__new__
# threading.Condition keeps its waiting threads in ``_waiters`` (CPython); without it every
# put notifies, as Queue.put does
_CONDITION_WAITERS = hasattr(threading.Condition(), "_waiters")


def receiver_copy(msg: Message, channel: Any, is_rx: bool, timestamp: float) -> Message:
    """What python-can's ``VirtualBus.send`` gives a receiver (its ``deepcopy`` of ``msg``
    with ``timestamp``, ``channel`` and ``is_rx`` set), slot by slot."""
    copy: Message = _new_message(Message)
    copy.timestamp = timestamp
    copy.arbitration_id = msg.arbitration_id
    copy.is_extended_id = msg.is_extended_id
    copy.is_remote_frame = msg.is_remote_frame
    copy.is_error_frame = msg.is_error_frame
    copy.channel = channel
    copy.dlc = msg.dlc
    copy.data = bytearray(msg.data)
    copy.is_fd = msg.is_fd
    copy.is_rx = is_rx
    copy.bitrate_switch = msg.bitrate_switch
    copy.error_state_indicator = msg.error_state_indicator
    return copy


def stamped_frame(timestamp: float, can_id: int, data: bytes, remote: bool = False) -> Message:
    """``Message(timestamp=..., arbitration_id=can_id, is_extended_id=False,
    is_remote_frame=remote, data=data)``, slot by slot (a remote frame has no data)."""
    msg: Message = _new_message(Message)
    msg.timestamp = timestamp
    msg.arbitration_id = can_id
    msg.is_extended_id = False
    msg.is_remote_frame = remote
    msg.is_error_frame = False
    msg.channel = None
    msg.is_fd = False
    msg.is_rx = True
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    msg.data = bytearray() if remote else bytearray(data)
    msg.dlc = len(msg.data)
    return msg


def put_unbounded(q: queue.Queue[Message], msg: Message) -> bool:
    """``q.put(msg)`` for a plain unbounded queue (False, nothing done, for any other:
    the caller puts as python-can does): appended under the queue's lock, a waiting
    getter woken."""
    if q.maxsize > 0 or type(q) is not queue.Queue:
        return False
    not_empty = q.not_empty
    with q.mutex:
        q.queue.append(msg)
        q.unfinished_tasks += 1
        if not _CONDITION_WAITERS or not_empty._waiters:  # type: ignore[attr-defined]
            not_empty.notify()
    return True


class LeanVirtualBus(VirtualBus):
    """A python-can virtual bus whose frames cost less (see the module docstring)."""

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        own = self.queue
        channel_id = self.channel_id
        for bus_queue in self.channel:  # the receivers' queues on this channel
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = receiver_copy(msg, channel_id, bus_queue is not own, timestamp)
            if put_unbounded(bus_queue, copy):
                continue
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise CanOperationError("Could not send message to one or more recipients")

    def send_owned(self, msg: Message) -> None:
        """``send`` for a frame made for this call alone: the caller never reads or changes
        ``msg`` again, so one receiver (the only one, in the embedded simulation: the
        master) takes it as it is, with ``channel``, ``is_rx`` and (unless
        ``preserve_timestamps``) the timestamp set; any other receivers get copies."""
        channel = self.channel
        if len(channel) != 2 or self.receive_own_messages:
            self.send(msg)
            return
        self._check_if_open()
        own = self.queue
        other = channel[1] if channel[0] is own else channel[0]
        if other is own:  # the channel changed under us (a bus opening or closing)
            self.send(msg)
            return
        if not self.preserve_timestamps:
            msg.timestamp = time.time()
        msg.channel = self.channel_id
        msg.is_rx = True
        if not put_unbounded(other, msg):
            other.put(msg)  # a bounded queue: waits for room, as ``send`` without a timeout

    def recv(self, timeout: float | None = None) -> Message | None:
        """python-can's ``recv``; a poll (timeout 0) without filters in one step."""
        if timeout != 0.0 or self._filters is not None:
            return super().recv(timeout)
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        q = self.queue
        with q.mutex:  # the lock every sender's put takes
            if not q.queue:
                return None
            msg: Message = q.queue.popleft()
            if q.maxsize > 0:
                q.not_full.notify()
        return msg

    def drain(self, into: list[Message], timeout: float = 0.0) -> int:
        """Every frame waiting, appended to ``into`` in arrival order (``recv(0)`` until
        None, in one step; first up to ``timeout`` s for one to come if none waits);
        returns how many."""
        if self._filters is not None:  # python-can's recv, which filters
            n = 0
            msg = self.recv(timeout)
            while msg is not None:
                into.append(msg)
                n += 1
                msg = self.recv(0.0)
            return n
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        q = self.queue
        with q.mutex:
            waiting = q.queue
            if not waiting and timeout > 0.0:
                q.not_empty.wait(timeout)  # releases the lock while it waits
            n = len(waiting)
            if n:
                into.extend(waiting)
                waiting.clear()
                if q.maxsize > 0:
                    q.not_full.notify_all()
        return n

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        """A poll (timeout 0) takes the frame under the queue's own lock, without
        ``Queue.get``'s timed wait; a timeout waits as python-can does."""
        if timeout != 0.0:
            return super()._recv_internal(timeout)
        self._check_if_open()
        q = self.queue
        with q.mutex:
            if not q.queue:
                return None, False
            msg: Message = q.queue.popleft()
            q.not_full.notify()
        return msg, False


def open_virtual(channel: Any) -> LeanVirtualBus:
    """One end of the embedded simulation's virtual bus ``channel`` (kernel-like stamps:
    a frame keeps the timestamp its sender gave it)."""
    return LeanVirtualBus(channel=channel, preserve_timestamps=True)
