"""The embedded simulation's virtual bus: python-can's, with a cheaper copy per receiver.
Each receiver gets what python-can's own VirtualBus would give it, field for field."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from dmcd.sim.virtual import LeanVirtualBus, open_virtual, receiver_copy, stamped_frame

FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
          "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
          "error_state_indicator")  # fmt: skip

FRAMES = [
    can.Message(timestamp=1.25, arbitration_id=0x181, data=b"\x37\x06\x01\x02\x03\x04\x05\x06",
                is_extended_id=False),
    can.Message(timestamp=2.5, arbitration_id=0x080, data=b"", is_extended_id=False),
    can.Message(timestamp=3.0, arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
    can.Message(timestamp=4.0, arbitration_id=0x701, is_remote_frame=True, dlc=1,
                is_extended_id=False),
]  # fmt: skip


def fields(msg: can.Message) -> tuple[object, ...]:
    return tuple(getattr(msg, f) for f in FIELDS)


@pytest.mark.parametrize("lean_sender", [True, False])
def test_every_receiver_gets_the_frame_python_can_would_give_it(lean_sender: bool) -> None:
    channel = f"t-{uuid.uuid4().hex}"
    sender = open_virtual(channel) if lean_sender else can.Bus(
        interface="virtual", channel=channel, preserve_timestamps=True)  # fmt: skip
    lean = open_virtual(channel)
    plain = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        for frame in FRAMES:
            sender.send(frame)
            got_lean, got_plain = lean.recv(0.0), plain.recv(0.0)
            assert got_lean is not None and got_plain is not None
            assert fields(got_lean) == fields(got_plain), frame
            assert got_lean is not got_plain and got_lean.data is not frame.data  # copies
            assert got_lean.is_rx and got_lean.timestamp == frame.timestamp
        assert lean.recv(0.0) is None and plain.recv(0.0) is None
        assert sender.recv(0.0) is None  # not its own frames
    finally:
        for bus in (sender, lean, plain):
            bus.shutdown()


def test_a_receiver_changing_its_copy_changes_no_other() -> None:
    channel = f"t-{uuid.uuid4().hex}"
    sender, a, b = (open_virtual(channel) for _ in range(3))
    try:
        sender.send(FRAMES[0])
        first, second = a.recv(0.0), b.recv(0.0)
        assert first is not None and second is not None
        first.data[0] = 0xFF
        first.timestamp = 99.0
        assert second.data[0] == 0x37 and second.timestamp == 1.25
    finally:
        for bus in (sender, a, b):
            bus.shutdown()


def test_a_wait_with_a_timeout_still_waits_and_a_closed_bus_refuses() -> None:
    channel = f"t-{uuid.uuid4().hex}"
    bus = LeanVirtualBus(channel=channel, preserve_timestamps=True)
    assert bus.recv(0.01) is None  # waited, nothing came
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.recv(0.0)


def test_the_copy_sets_every_field_a_message_has() -> None:
    # a field python-can adds to Message would be left unset by the slot-by-slot copy
    assert set(can.Message.__slots__) - {"__weakref__"} == set(FIELDS)
    for frame in FRAMES:
        copy = receiver_copy(frame, "ch", True, 7.5)
        plain = copy_of(frame)
        plain.timestamp, plain.channel, plain.is_rx = 7.5, "ch", True
        assert fields(copy) == fields(plain) and copy.data is not frame.data


def copy_of(msg: can.Message) -> can.Message:
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                       is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                       is_error_frame=msg.is_error_frame, channel=msg.channel, dlc=msg.dlc,
                       data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=msg.is_rx,
                       bitrate_switch=msg.bitrate_switch,
                       error_state_indicator=msg.error_state_indicator)  # fmt: skip


@pytest.mark.parametrize(("data", "remote"), [(b"\x05", False), (b"", False),
                                              (bytes(range(8)), False), (b"", True)])  # fmt: skip
def test_a_stamped_frame_is_the_constructors(data: bytes, remote: bool) -> None:
    made = stamped_frame(0.125, 0x701, data, remote)
    expected = can.Message(timestamp=0.125, arbitration_id=0x701, is_extended_id=False,
                           is_remote_frame=remote, data=data, check=True)  # fmt: skip
    assert fields(made) == fields(expected) and isinstance(made.data, bytearray)


@pytest.mark.parametrize("others", [1, 2])
def test_an_owned_frame_reaches_every_receiver_as_python_can_would_give_it(others: int) -> None:
    channel = f"t-{uuid.uuid4().hex}"
    sender = open_virtual(channel)
    plain = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    extra = [open_virtual(channel) for _ in range(others - 1)]
    try:
        for frame in FRAMES:
            expected = copy_of(frame)
            expected.channel, expected.is_rx = channel, True
            owned = copy_of(frame)
            sender.send_owned(owned)
            for bus in (plain, *extra):
                got = bus.recv(0.0)
                assert got is not None and fields(got) == fields(expected), frame
            if others == 1:
                assert got is owned  # the only receiver takes it as it is
        assert sender.recv(0.0) is None and plain.recv(0.0) is None
    finally:
        for bus in (sender, plain, *extra):
            bus.shutdown()


def test_a_poll_honours_filters_as_python_can_does() -> None:
    channel = f"t-{uuid.uuid4().hex}"
    sender = open_virtual(channel)
    lean = open_virtual(channel)
    try:
        lean.set_filters([{"can_id": 0x180, "can_mask": 0x780, "extended": False}])
        sender.send(FRAMES[1])  # 0x080: filtered out
        sender.send(FRAMES[0])  # 0x181: passes
        assert lean.recv(0.0) is None  # python-can: one frame tried per poll
        got = lean.recv(0.0)
        assert got is not None and got.arbitration_id == 0x181
        lean.set_filters(None)
        sender.send(FRAMES[1])
        got = lean.recv(0)
        assert got is not None and got.arbitration_id == 0x080
    finally:
        sender.shutdown()
        lean.shutdown()


def test_a_receiver_waiting_in_another_thread_is_woken_by_a_frame() -> None:
    channel = f"t-{uuid.uuid4().hex}"
    sender = open_virtual(channel)
    waiter = open_virtual(channel)
    got: list[can.Message | None] = []
    try:
        thread = threading.Thread(target=lambda: got.append(waiter.recv(10.0)))
        thread.start()
        deadline = time.monotonic() + 10.0  # until the receiver waits on its queue
        while not waiter.queue.not_empty._waiters and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.001)
        sender.send_owned(copy_of(FRAMES[0]))
        thread.join(10.0)
        assert not thread.is_alive() and got and got[0] is not None
        assert got[0].arbitration_id == 0x181
    finally:
        sender.shutdown()
        waiter.shutdown()


def test_a_bounded_receiver_queue_is_served_as_python_can_serves_it() -> None:
    channel = f"t-{uuid.uuid4().hex}"
    sender = open_virtual(channel)
    bounded = LeanVirtualBus(channel=channel, preserve_timestamps=True, rx_queue_size=1)
    try:
        sender.send(FRAMES[0])
        with pytest.raises(can.CanOperationError):
            sender.send(FRAMES[1], timeout=0.01)  # full: python-can waits, then refuses
        got = bounded.recv(0.0)
        assert got is not None and got.arbitration_id == 0x181 and bounded.recv(0.0) is None
        sender.send_owned(copy_of(FRAMES[1]))  # room again: an owned frame goes in
        got = bounded.recv(0.0)
        assert got is not None and got.arbitration_id == 0x080 and bounded.recv(0.0) is None
    finally:
        sender.shutdown()
        bounded.shutdown()
