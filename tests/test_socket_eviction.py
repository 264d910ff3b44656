"""Eviction of idle connections from a full command socket.

:data:`~dmcd.server.socket_server.MAX_CLIENTS` connections that connect and say nothing
used to lock every operator out until they went away. Now, when the server is full, a new
connection takes the place of the one idle longest, if that one has been silent for
``idle_evict_s`` and holds nothing (no subscription, no request queued, being answered or
deferred, no unfinished line, no pending output); only when none qualifies is the new one
refused, as before.

A real :class:`SocketServer` on a temporary Unix socket, serviced by hand in this thread
(``service`` with a short budget, as between cycles), a scripted dispatch. Every wait is
bounded; every socket is closed at the end.
"""

from __future__ import annotations

import json
import math
import re
import select
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from dmcd.server import protocol
from dmcd.server import socket_server as ss
from dmcd.server.protocol import Request, RpcError
from dmcd.server.socket_server import DEFERRED, Client, SocketServer

IDLE_S = 0.2
"""``idle_evict_s`` of these tests: short, so that they are quick."""
BUDGET_NS = 2_000_000
"""What each ``service`` call gets (a window between cycles)."""
WAIT_S = 5.0
"""Bound of every wait."""
BIG_BYTES = 600_000
"""A result more than a socket buffer takes (less than ``MAX_OUTPUT_BYTES``)."""


def req(i: Any, method: str, **params: Any) -> bytes:
    body = {"jsonrpc": "2.0", "id": i, "method": method, "params": params}
    return json.dumps(body).encode() + b"\n"


class Bench:
    """A SocketServer on a short temporary path, its dispatch, the test's connections."""

    def __init__(self, **kw: Any) -> None:
        self.dir = tempfile.mkdtemp(dir="/tmp", prefix="dmcd-ev-")  # AF_UNIX: 107 bytes
        self.path = f"{self.dir}/s.sock"
        self.waiters: list[tuple[Client, Any]] = []
        self.server = SocketServer(self.path, self.dispatch, **kw)
        self.socks: list[socket.socket] = []

    def dispatch(self, client: Client, request: Request) -> Any:
        if request.method == "status":
            return {"ok": True}
        if request.method == "subscribe":
            client.subscription = {"fields": ["t"], "rate_hz": 1.0}
            return {}
        if request.method == "big":
            return "x" * BIG_BYTES
        if request.method == "wait":
            self.waiters.append((client, request.id))
            return DEFERRED
        raise RpcError(protocol.METHOD_NOT_FOUND, f"no method {request.method}")

    def connect(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.socks.append(sock)
        sock.settimeout(WAIT_S)
        sock.connect(self.path)  # queued in the backlog: accepted by a later service
        return sock

    def spin(self, until: Callable[[], bool]) -> None:
        """Service until ``until()``, within :data:`WAIT_S`."""
        end = time.monotonic() + WAIT_S
        while time.monotonic() < end:
            self.server.service(time.monotonic_ns() + BUDGET_NS)
            if until():
                return
            time.sleep(0.0005)
        raise AssertionError("the condition did not hold in time")

    def fill(self, n: int) -> list[socket.socket]:
        """``n`` more connections, accepted; each accepted after the one before."""
        socks: list[socket.socket] = []
        for _ in range(n):

            def grew(before: int = len(self.server.clients)) -> bool:
                return len(self.server.clients) > before

            socks.append(self.connect())
            self.spin(grew)
        return socks

    def call(self, sock: socket.socket, method: str, i: Any = 1, **params: Any) -> Any:
        """One request on ``sock``, serviced until it is answered; its response."""
        sock.sendall(req(i, method, **params))
        self.spin(lambda: readable(sock))
        return read(sock)

    def close(self) -> None:
        for sock in self.socks:
            sock.close()
        self.server.close()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def bench() -> Iterator[Callable[..., Bench]]:
    made: list[Bench] = []

    def make(idle_evict_s: float = IDLE_S, **kw: Any) -> Bench:
        b = Bench(idle_evict_s=idle_evict_s, **kw)
        made.append(b)
        return b

    try:
        yield make
    finally:
        for b in made:
            b.close()


def readable(sock: socket.socket) -> bool:
    return bool(select.select([sock], [], [], 0)[0])


def read(sock: socket.socket) -> Any:
    """The next line on ``sock`` as JSON (None at EOF), within its timeout."""
    buf = bytearray()
    while not buf.endswith(b"\n"):
        data = sock.recv(1)  # one byte at a time: what follows the line stays in the socket
        if not data:
            assert not buf, f"EOF in the middle of a line: {bytes(buf)!r}"
            return None
        buf += data
    return json.loads(buf)


def assert_overloaded_then_eof(sock: socket.socket, words: str) -> str:
    doc = read(sock)
    assert doc is not None, "closed without a notice"
    assert doc["id"] is None and doc["error"]["code"] == protocol.OVERLOADED, doc
    assert words in doc["error"]["message"], doc
    assert read(sock) is None  # then closed
    message: str = doc["error"]["message"]
    return message


def assert_untouched(sock: socket.socket) -> None:
    """Nothing came on ``sock``: no notice, no EOF."""
    assert not readable(sock)


def wait_idle(b: Bench) -> None:
    """Until every connection has been silent for ``idle_evict_s`` (and a margin)."""
    newest_ns = max(c.last_recv_ns for c in b.server.clients)
    time.sleep(max(0.0, (newest_ns + b.server.idle_evict_ns) / 1e9 - time.monotonic()) + 0.02)


# -- the tests --------------------------------------------------------------------------------


def test_the_longest_idle_connection_makes_room(bench: Callable[..., Bench]) -> None:
    b = bench()
    first = b.fill(1)[0]
    time.sleep(0.005)  # strictly the oldest
    rest = b.fill(ss.MAX_CLIENTS - 1)
    assert len(b.server.clients) == ss.MAX_CLIENTS
    wait_idle(b)
    newcomer = b.connect()
    b.spin(lambda: b.server.evicted == 1)
    assert b.call(newcomer, "status", "s") == {"jsonrpc": "2.0", "id": "s", "result": {"ok": True}}
    message = assert_overloaded_then_eof(first, "idle to make room for a new client")
    assert re.fullmatch(r"closed after \d+\.\d s idle to make room for a new client", message)
    assert b.server.evicted == 1 and b.server.refused == 0
    assert len(b.server.clients) == ss.MAX_CLIENTS
    for sock in rest:
        assert_untouched(sock)
    # the selector and the clients agree: the evicted one is in neither
    registered = {key.data for key in b.server.selector.get_map().values()} - {None}
    assert registered == set(b.server.clients)


def test_newcomers_take_the_places_of_the_idle_ones_oldest_first(
    bench: Callable[..., Bench],
) -> None:
    b = bench()
    old = []
    for _ in range(3):
        old += b.fill(1)
        time.sleep(0.005)
    rest = b.fill(ss.MAX_CLIENTS - 3)
    wait_idle(b)
    newcomers = [b.connect() for _ in range(3)]  # a burst: accepted in one call
    b.spin(lambda: b.server.evicted == 3)
    for sock in old:
        assert_overloaded_then_eof(sock, "to make room")
    for i, sock in enumerate(newcomers):
        assert b.call(sock, "status", i)["result"] == {"ok": True}
    for sock in rest:
        assert_untouched(sock)
    assert b.server.refused == 0 and len(b.server.clients) == ss.MAX_CLIENTS


def test_before_idle_evict_s_a_newcomer_is_refused(bench: Callable[..., Bench]) -> None:
    b = bench(idle_evict_s=60.0)  # nobody can be idle that long in this test
    socks = b.fill(ss.MAX_CLIENTS)
    newcomer = b.connect()
    b.spin(lambda: b.server.refused == 1)
    assert_overloaded_then_eof(newcomer, f"too many clients ({ss.MAX_CLIENTS})")
    assert b.server.evicted == 0 and len(b.server.clients) == ss.MAX_CLIENTS
    for sock in socks:
        assert_untouched(sock)


def test_subscribed_and_recently_active_connections_are_kept(bench: Callable[..., Bench]) -> None:
    b = bench(idle_evict_s=0.5)  # room for the "recent" one to stay recent on a slow machine
    subscribed, active, oldest_idle = (b.fill(1)[0] for _ in range(3))
    time.sleep(0.005)
    rest = b.fill(ss.MAX_CLIENTS - 3)
    assert b.call(subscribed, "subscribe")["result"] == {}
    wait_idle(b)  # the subscription is old news too
    assert b.call(active, "status")["result"] == {"ok": True}  # bytes just now
    newcomer = b.connect()
    b.spin(lambda: b.server.evicted == 1)
    assert_overloaded_then_eof(oldest_idle, "to make room")
    assert b.call(newcomer, "status")["result"] == {"ok": True}
    for sock in (subscribed, active, *rest):
        assert_untouched(sock)
    assert b.server.refused == 0


def test_when_every_connection_is_subscribed_a_newcomer_is_refused(
    bench: Callable[..., Bench],
) -> None:
    b = bench()
    socks = b.fill(ss.MAX_CLIENTS)
    for i, sock in enumerate(socks):
        sock.sendall(req(i, "subscribe"))
    b.spin(lambda: all(c.subscription is not None and not c.out for c in b.server.clients))
    for sock in socks:
        assert read(sock)["result"] == {}
    wait_idle(b)
    newcomer = b.connect()
    b.spin(lambda: b.server.refused == 1)
    assert_overloaded_then_eof(newcomer, "too many clients")
    assert b.server.evicted == 0 and len(b.server.clients) == ss.MAX_CLIENTS
    for sock in socks:
        assert_untouched(sock)


def test_a_connection_in_the_middle_of_a_line_is_not_evicted(bench: Callable[..., Bench]) -> None:
    b = bench()  # line_timeout_s: the default 5 s, far beyond this test
    midline = b.fill(1)[0]
    midline.sendall(b'{"jsonrpc":"2.0","id":1,')  # no newline
    b.spin(lambda: b.server.clients[0].lines.pending_bytes > 0)
    oldest_idle = b.fill(1)[0]  # silent since after the line began
    time.sleep(0.005)
    rest = b.fill(ss.MAX_CLIENTS - 2)
    wait_idle(b)  # every one idle, the one with the unfinished line the longest
    assert all(
        time.monotonic_ns() - c.last_recv_ns >= b.server.idle_evict_ns for c in b.server.clients
    )
    newcomer = b.connect()
    b.spin(lambda: b.server.evicted == 1)
    assert_overloaded_then_eof(oldest_idle, "to make room")
    assert_untouched(midline)
    for sock in rest:
        assert_untouched(sock)
    # the line is still whole once finished
    midline.sendall(b'"method":"status"}\n')
    b.spin(lambda: readable(midline))
    assert read(midline) == {"jsonrpc": "2.0", "id": 1, "result": {"ok": True}}
    assert b.call(newcomer, "status")["result"] == {"ok": True}


def test_a_deferred_request_keeps_its_connection_until_answered(
    bench: Callable[..., Bench],
) -> None:
    b = bench()
    waiting = b.fill(1)[0]
    waiting.sendall(req("w", "wait"))
    b.spin(lambda: len(b.waiters) == 1)
    client, wid = b.waiters.pop()
    oldest_idle = b.fill(1)[0]
    time.sleep(0.005)
    rest = b.fill(ss.MAX_CLIENTS - 2)
    assert client.awaiting == 1
    wait_idle(b)
    newcomer = b.connect()
    b.spin(lambda: b.server.evicted == 1)
    assert_overloaded_then_eof(oldest_idle, "to make room")  # not the one waiting
    assert_untouched(waiting)
    client.send(protocol.notification("telemetry", {"t": 0}))  # not the answer
    assert client.awaiting == 1
    client.send(protocol.response(wid, {"done": True}))  # as the daemon answers a wait
    assert client.awaiting == 0
    b.spin(lambda: readable(waiting))
    assert read(waiting)["method"] == "telemetry"
    assert read(waiting) == {"jsonrpc": "2.0", "id": "w", "result": {"done": True}}
    # answered and silent since: now it is the oldest idle one
    wait_idle(b)
    assert b.call(newcomer, "status")["result"] == {"ok": True}
    late = b.connect()
    b.spin(lambda: b.server.evicted == 2)
    assert_overloaded_then_eof(waiting, "to make room")
    assert b.call(late, "status")["result"] == {"ok": True}
    for sock in rest:
        assert_untouched(sock)


def test_a_connection_with_answers_pending_is_not_evicted(bench: Callable[..., Bench]) -> None:
    b = bench()
    slow = b.fill(1)[0]
    slow.sendall(req("big", "big"))  # and reads nothing yet
    b.spin(lambda: b.server.requests == 1 and bool(b.server.clients[0].out))
    oldest_idle = b.fill(1)[0]
    time.sleep(0.005)
    rest = b.fill(ss.MAX_CLIENTS - 2)
    wait_idle(b)
    newcomer = b.connect()
    b.spin(lambda: b.server.evicted == 1)
    assert_overloaded_then_eof(oldest_idle, "to make room")
    assert b.server.clients[0].out  # still pending, still there
    got = bytearray()
    end = time.monotonic() + WAIT_S
    while not got.endswith(b"\n") and time.monotonic() < end:
        b.server.service(time.monotonic_ns() + BUDGET_NS)
        if readable(slow):
            got += slow.recv(1 << 16)
    assert json.loads(got) == {"jsonrpc": "2.0", "id": "big", "result": "x" * BIG_BYTES}
    assert b.call(newcomer, "status")["result"] == {"ok": True}
    for sock in rest:
        assert_untouched(sock)


def test_bytes_not_yet_read_count_as_activity(bench: Callable[..., Bench]) -> None:
    """The oldest one sent a request that select reported but nobody read yet (it arrived
    in the same cycle as the newcomer): it is not idle, the newcomer is refused."""
    b = bench()
    socks = b.fill(ss.MAX_CLIENTS)
    wait_idle(b)
    socks[0].sendall(req(1, "status"))
    newcomer = b.connect()
    b.server._accept(time.monotonic_ns() + BUDGET_NS)  # the accept before the read
    assert b.server.evicted == 0 and b.server.refused == 1
    assert_overloaded_then_eof(newcomer, "too many clients")
    b.spin(lambda: readable(socks[0]))
    assert read(socks[0])["result"] == {"ok": True}


@pytest.mark.parametrize("idle_evict_s", [0.0, -1.0, math.nan, math.inf])
def test_idle_evict_s_is_validated(idle_evict_s: float) -> None:
    with pytest.raises(ValueError, match="idle_evict_s"):
        SocketServer("/nonexistent/never-bound.sock", lambda c, r: None, idle_evict_s=idle_evict_s)


def test_the_default_is_idle_evict_s() -> None:
    d = tempfile.mkdtemp(dir="/tmp", prefix="dmcd-ev-")
    try:
        server = SocketServer(f"{d}/s.sock", lambda c, r: None)
        try:
            assert server.idle_evict_ns == int(ss.IDLE_EVICT_S * 1e9) == 10 * 10**9
            assert server.evicted == 0
        finally:
            server.close()
    finally:
        shutil.rmtree(d, ignore_errors=True)
