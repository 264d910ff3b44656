"""Abuse of the command socket: what a hostile or broken client can do to ``dmcd run``.

Two layers. The first tests drive :class:`SocketServer` in this process, calling
``service`` by hand, to pin down the server's rules deterministically (regression tests
of the bugs found here): the time budget is kept one request (one batch element) at a
time, clients with work take turns, a client that does not read is dropped, a line left
unfinished times out, EOF still gets the answers, a burst of connections is accepted (or
refused with OVERLOADED) at once, ``accept`` errors are never fatal.

The rest run the real daemon (the embedded default: two simulated drives, in real time)
as a subprocess, one for the module (started again after a test that leaves it unhealthy,
so that one failure does not fail the rest), and abuse its socket: random bytes, an oversized
line, a slow client, thousands of connections, invalid UTF-8, deep nesting, NaN and
Infinity, half-closed sockets, a flood of tiny lines, a client that never reads. After
each, the daemon must still answer ``status`` and hold its position, and its file
descriptors return to their baseline. Every socket has a timeout; the daemon is killed
in a ``finally``.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmcd.server import protocol
from dmcd.server import socket_server as ss
from dmcd.server.protocol import LineBuffer, LineTooLong, Request, RpcError
from dmcd.server.socket_server import DEFERRED, Client, SocketServer
from tests.test_daemon import wait_for_socket

TOLERANCE_M = 3e-6  # simulation.settle_tolerance_m: "holds its position" (the true one)
NOISE_M = 10e-6  # the measured position dithers a few encoder counts (0.77 µm) around it
STATUS = b'{"jsonrpc":"2.0","id":"s","method":"status"}\n'


# -- talking to a daemon (shared with test_fuzz_daemon) -------------------------------------


def connect(path: Path | str, timeout_s: float = 5.0) -> socket.socket:
    """A blocking connect (a full backlog makes it wait, not fail), then a timeout."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(timeout_s)
        for _ in range(200):  # a non-blocking AF_UNIX connect fails with EAGAIN when full
            try:
                sock.connect(str(path))
                break
            except BlockingIOError:
                time.sleep(0.01)
        else:
            raise TimeoutError(f"cannot connect to {path}: backlog full")
    except BaseException:
        sock.close()
        raise
    return sock


class Lines:
    """Reads one socket line by line (JSON documents), with its timeout."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = bytearray()
        self.eof = False

    def readline(self) -> bytes:
        """One line with its newline, b"" at EOF; raises TimeoutError."""
        while (end := self.buf.find(b"\n")) < 0:
            if self.eof:
                return b""
            try:
                data = self.sock.recv(1 << 16)
            except ConnectionResetError:
                data = b""
            if not data:
                self.eof = True
                continue
            self.buf += data
        line = bytes(self.buf[: end + 1])
        del self.buf[: end + 1]
        return line

    def read(self) -> Any:
        """The next response (a dict, or a list for a batch), telemetry skipped; None at EOF."""
        while True:
            line = self.readline()
            if not line:
                return None
            doc = json.loads(line)
            if isinstance(doc, dict) and "method" in doc and "id" not in doc:
                continue  # a telemetry notification of a subscription
            return doc

    def at_eof(self) -> bool:
        """Whether the peer closed: skips telemetry, fails on any other line."""
        doc = self.read()
        assert doc is None, f"expected a disconnect, got {doc}"
        return True


def call(path: Path | str, method: str, timeout_s: float = 5.0, **params: Any) -> Any:
    """One request on a fresh connection; its response."""
    with connect(path, timeout_s) as sock:
        body = {"jsonrpc": "2.0", "id": 1, "method": method, "params": params}
        sock.sendall(json.dumps(body).encode() + b"\n")
        return Lines(sock).read()


@dataclass
class Daemon:
    """A running ``dmcd run`` subprocess and what it looked like at the start."""

    proc: subprocess.Popen[bytes]
    path: Path
    start: dict[str, Any] = field(default_factory=dict)
    fd_baseline: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def status(self) -> dict[str, Any]:
        doc = call(self.path, "status")
        assert doc is not None and "result" in doc, doc
        result: dict[str, Any] = doc["result"]
        return result

    def fds(self) -> int:
        return len(os.listdir(f"/proc/{self.pid}/fd"))

    def assert_healthy(self) -> dict[str, Any]:
        """Alive, answering, holding where it started: the same target and reference, the
        (simulated) true position within TOLERANCE_M of where it was, the measured one
        within its noise."""
        assert self.proc.poll() is None, "the daemon died"
        status = self.status()
        assert_holds(self.start, status)
        return status

    def assert_fds_back(self, timeout_s: float = 3.0) -> None:
        """The daemon's descriptors return to the baseline (no leak)."""
        deadline = time.monotonic() + timeout_s
        while (n := self.fds()) > self.fd_baseline and time.monotonic() < deadline:
            time.sleep(0.05)
        assert n <= self.fd_baseline, f"{n} descriptors open, {self.fd_baseline} at the start"


@contextlib.contextmanager
def running_daemon(tmp: Path) -> Iterator[Daemon]:
    """``dmcd run`` on a temporary socket; killed on the way out whatever happens."""
    path = tmp / "dmcd.sock"
    state = tmp / "state"  # flight recordings (dump, faults) stay in the test's directory
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "STATE_DIRECTORY": str(state),
           "XDG_STATE_HOME": str(state)}  # fmt: skip
    # the overrun fault on its default (the simulation's: 400 deadlines skipped within
    # 1000 cycles, which a VM's stall of 0.1 s or more rides out; test_stall shows it)
    command = [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path)]
    log = tmp / "dmcd-run.err"  # a file: a pipe nobody reads would only lose the lines
    with log.open("wb") as stderr:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, env=env)
    try:
        wait_for_socket(proc, path, log)
        daemon = Daemon(proc, path)
        # past the start-up transient, counted in the daemon's own cycles: the motors take
        # up their backlash under the first preload and knock the cart (8.7 µm in
        # lockstep), and the standstill hold brings it back onto its target within ~0.3 s
        # (1000 cycles and settled: judged from where it came to rest, however the host
        # scheduled the start)
        deadline = time.monotonic() + 10.0
        while not ((status := daemon.status())["cycle"]["cycles"] >= 1000 and status["settled"]):
            assert time.monotonic() < deadline, f"not settled 10 s after start: {status}"
            time.sleep(0.05)
        daemon.start = daemon.status()
        assert daemon.start["state"] == "holding", daemon.start
        daemon.fd_baseline = daemon.fds()
        yield daemon
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


def assert_holds(start: dict[str, Any], status: dict[str, Any]) -> None:
    """``status`` shows the cart holding where ``start`` did."""
    assert status["state"] == "holding" and status["motion"] == "hold", (
        status["state"],
        status["motion"],
        status["fault_detail"],
        status["cycle"],
    )
    assert status["target"] == start["target"] and status["reference"] == start["reference"], (
        f"the reference moved: {start['target']} -> {status['target']}"
    )
    if status["true_position"] is not None:
        moved = abs(status["true_position"] - start["true_position"])
        assert moved <= TOLERANCE_M, f"the cart moved {moved * 1e6:.2f} µm"
    off = abs(status["position"] - start["target"])
    assert off <= NOISE_M, f"measured {off * 1e6:.2f} µm off the target"


def expected_answers(data: bytes) -> list[tuple[Any, int | str]]:
    """What the protocol says ``data`` must be answered with: (id, error code or "result"),
    in order, for lines that are neither notifications nor valid requests of the methods
    that act (only errors are expected from what these tests send)."""
    out: list[tuple[Any, int | str]] = []
    for line in LineBuffer().feed(data):
        assert not isinstance(line, LineTooLong)
        parsed = protocol.parse_line(line)
        for item in parsed if isinstance(parsed, list) else [parsed]:
            if isinstance(item, protocol.ErrorResponse):
                out.append((item.id, item.error.code))
                continue
            try:
                protocol.validate(item.method, item.params)
            except RpcError as exc:
                if not item.is_notification:
                    out.append((item.id, exc.code))
                continue
            raise AssertionError(f"a valid request in the abuse data: {item}")
    return out


def flatten(doc: Any) -> list[dict[str, Any]]:
    return doc if isinstance(doc, list) else [doc]


def kind(obj: dict[str, Any]) -> int | str:
    """A response's error code, or "result"; checks the envelope."""
    assert obj["jsonrpc"] == "2.0" and "id" in obj, obj
    if "result" in obj:
        assert set(obj) == {"jsonrpc", "id", "result"}, obj
        return "result"
    assert set(obj) == {"jsonrpc", "id", "error"}, obj
    err = obj["error"]
    assert isinstance(err["message"], str) and err["message"], obj
    assert err["code"] in protocol.ERROR_CODES, obj
    code: int = err["code"]
    return code


# -- the server's rules, in this process ----------------------------------------------------


class Harness:
    """A SocketServer in this process with a scripted dispatch, serviced by hand."""

    def __init__(self, tmp: Path, dispatch: Callable[[Client, Request], Any], **kw: Any) -> None:
        self.path = str(tmp / "s.sock")
        self.server = SocketServer(self.path, dispatch, **kw)
        self.socks: list[socket.socket] = []

    def client(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.connect(self.path)
        sock.settimeout(2.0)
        self.socks.append(sock)
        return sock

    def spin(self, until: Callable[[], bool], budget_ns: int = 10**9, limit: int = 5000) -> int:
        """Service (each call with ``budget_ns``) until ``until()``; the calls made."""
        for n in range(1, limit + 1):
            self.server.service(time.monotonic_ns() + budget_ns)
            if until():
                return n
            time.sleep(0.0002)
        raise AssertionError("the condition did not hold")

    def close(self) -> None:
        for sock in self.socks:
            sock.close()
        self.server.close()


@pytest.fixture
def harness(tmp_path: Path) -> Iterator[Callable[..., Harness]]:
    made: list[Harness] = []

    def make(dispatch: Callable[[Client, Request], Any] | None = None, **kw: Any) -> Harness:
        h = Harness(tmp_path, dispatch or (lambda c, r: {"ok": r.id}), **kw)
        made.append(h)
        return h

    try:
        yield make
    finally:
        for h in made:
            h.close()


def busy(ms: float) -> None:
    end = time.monotonic_ns() + int(ms * 1e6)
    while time.monotonic_ns() < end:
        pass


def req(i: Any, method: str = "m") -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": i, "method": method}).encode() + b"\n"


def test_the_budget_is_kept_one_request_at_a_time(harness: Callable[..., Harness]) -> None:
    """Regression: a read used to dispatch every line it framed (64 KiB of requests in one
    go, hundreds of ms); now a request starts only while time is left."""
    calls: list[Any] = []

    def slow(client: Client, r: Request) -> Any:
        busy(1.0)
        calls.append(r.id)
        return r.id

    h = harness(slow)
    sock = h.client()
    sock.sendall(b"".join(req(i) for i in range(200)))
    h.spin(lambda: bool(h.server.clients))  # accepted: its lines are read next time
    h.server.service(
        time.monotonic_ns() + 3_000_000
    )  # read, then work for 3 ms  # 3 ms: at most 4 requests of 1 ms
    assert 1 <= len(calls) <= 4
    h.spin(lambda: len(calls) == 200)
    reader = Lines(sock)
    assert [reader.read()["id"] for _ in range(200)] == list(range(200))  # all, in order


def test_a_batch_is_answered_an_element_per_turn(harness: Callable[..., Harness]) -> None:
    calls: list[Any] = []

    def slow(client: Client, r: Request) -> Any:
        busy(1.0)
        calls.append(r.id)
        return r.id

    h = harness(slow)
    sock = h.client()
    batch = [{"jsonrpc": "2.0", "id": i, "method": "m"} for i in range(32)]
    sock.sendall(json.dumps(batch).encode() + b"\n")
    h.spin(lambda: bool(h.server.clients))  # accepted: its lines are read next time
    h.server.service(time.monotonic_ns() + 3_000_000)  # read, then work for 3 ms
    assert 1 <= len(calls) <= 4  # not the 32 ms of the whole batch in one cycle
    h.spin(lambda: len(calls) == 32)
    answer = Lines(sock).read()
    assert [a["result"] for a in answer] == list(range(32))  # one array line, in order


def test_clients_with_work_take_turns(harness: Callable[..., Harness]) -> None:
    """A client with a deep queue does not starve one with a single request."""
    order: list[Any] = []

    def slow(client: Client, r: Request) -> Any:
        busy(0.5)
        order.append(r.id)
        return r.id

    h = harness(slow)
    flood, single = h.client(), h.client()
    flood.sendall(b"".join(req(f"f{i}") for i in range(500)))
    h.spin(lambda: len(h.server.clients) == 2)
    h.server.service(time.monotonic_ns() + 1_000_000)  # the flood is read and started on
    assert h.server.clients[0].queue or h.server.clients[1].queue
    single.sendall(req("single"))
    h.spin(lambda: "single" in order, budget_ns=1_000_000, limit=50)
    assert order.index("single") <= 4
    assert Lines(single).read()["result"] == "single"


def test_a_client_that_does_not_read_is_dropped(harness: Callable[..., Harness]) -> None:
    """Regression: its output stopped growing at MAX_OUTPUT_BYTES but it was never closed
    (the answer that did not fit was dropped and the rest waited to be flushed forever),
    and its requests kept being dispatched."""
    big = "x" * 20_000
    h = harness(lambda c, r: big)
    sock = h.client()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    sent = 0
    peak = 0

    def gone() -> bool:
        nonlocal sent, peak
        with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionResetError):
            while sent < 2000:
                sock.send(req(sent))
                sent += 1
        for c in h.server.clients:
            peak = max(peak, len(c.out))
        return h.server.dropped == 1 and not h.server.clients

    h.spin(gone, budget_ns=2_000_000)
    assert peak <= ss.MAX_OUTPUT_BYTES
    assert h.server.requests < 200  # ~1 MiB of 20 kB answers, then no more dispatching


def test_an_unfinished_line_times_out(harness: Callable[..., Harness]) -> None:
    """Regression: a line begun and never finished held a client slot forever (64 such
    connections locked everyone out with OVERLOADED)."""
    h = harness(line_timeout_s=0.3)
    slow, prompt = h.client(), h.client()
    slow.sendall(b'{"jsonrpc": "2.0", ')
    started = time.monotonic()
    h.spin(lambda: len(h.server.clients) == 2, budget_ns=1_000_000)
    prompt.sendall(req(1))
    drip = iter(b'"id": 1, "method": "status"')
    last = 0.0

    def closed() -> bool:
        nonlocal last
        if time.monotonic() - last > 0.02 and (b := next(drip, None)) is not None:
            slow.send(bytes([b]))  # a byte every 20 ms, never the newline: slowloris
            last = time.monotonic()
        return len(h.server.clients) == 1

    h.spin(closed, budget_ns=1_000_000)
    assert time.monotonic() - started >= 0.3
    assert Lines(prompt).read()["result"] == {"ok": 1}  # the other one was served
    reader = Lines(slow)
    doc = reader.read()
    assert doc["id"] is None and doc["error"]["code"] == protocol.INVALID_REQUEST
    assert "unfinished" in doc["error"]["message"]
    assert reader.at_eof()
    assert h.server.timed_out == 1


def test_completed_lines_restart_the_line_clock(harness: Callable[..., Harness]) -> None:
    """A client always in the middle of its next line, but finishing one every 0.1 s, is
    not a slow client."""
    h = harness(line_timeout_s=0.3)
    sock = h.client()
    sock.setblocking(False)
    sock.sendall(b"{")
    end = time.monotonic() + 0.8
    i = 0
    while time.monotonic() < end:
        sock.sendall(b'"jsonrpc": "2.0", "id": %d, "method": "m"}\n{' % i)
        i += 1
        h.spin(lambda: True, budget_ns=1_000_000)
        time.sleep(0.1)
        with contextlib.suppress(BlockingIOError):
            sock.recv(1 << 16)
    assert len(h.server.clients) == 1 and h.server.timed_out == 0


def test_eof_still_gets_every_answer(harness: Callable[..., Harness]) -> None:
    """Regression: EOF closed the connection at once, dropping answers not yet sent (here
    more than the socket buffer holds)."""
    big = "y" * 300_000
    h = harness(lambda c, r: big)
    sock = h.client()
    sock.sendall(req(1) + req(2) + req(3))
    sock.shutdown(socket.SHUT_WR)
    reader = Lines(sock)
    got: list[Any] = []
    deadline = time.monotonic() + 5
    while len(got) < 3 and time.monotonic() < deadline:
        h.server.service(time.monotonic_ns() + 1_000_000)
        with contextlib.suppress(TimeoutError):
            sock.settimeout(0.001)
            doc = reader.read()
            if doc is not None:
                got.append(doc)
    assert [d["id"] for d in got] == [1, 2, 3] and got[0]["result"] == big
    h.spin(lambda: not h.server.clients)
    sock.settimeout(2.0)
    assert reader.at_eof()


def test_an_oversized_line_ends_the_connection_after_what_came_before(
    harness: Callable[..., Harness],
) -> None:
    calls: list[Any] = []

    def record(client: Client, r: Request) -> Any:
        calls.append(r.id)
        return r.id

    h = harness(record)
    sock = h.client()
    sock.sendall(req(1) + b"x" * (protocol.MAX_LINE_BYTES + 10) + b"\n" + req(2))
    h.spin(lambda: not h.server.clients)
    reader = Lines(sock)
    assert reader.read()["id"] == 1
    assert reader.read()["error"]["code"] == protocol.INVALID_REQUEST
    assert reader.at_eof()
    assert calls == [1]  # what followed the oversized line was not run


def test_a_burst_of_connections_is_accepted_at_once(harness: Callable[..., Harness]) -> None:
    """Regression: one connection was accepted per cycle behind a backlog of 16, so a
    burst made non-blocking connects fail with EAGAIN; now the cap is applied at once."""
    h = harness()
    socks = [h.client() for _ in range(100)]  # within the backlog: no accept yet
    calls = h.spin(lambda: h.server.refused == 100 - ss.MAX_CLIENTS)
    assert calls <= 2  # MAX_ACCEPTS at a time
    assert len(h.server.clients) == ss.MAX_CLIENTS
    refusals = 0
    for sock in socks[ss.MAX_CLIENTS :]:
        reader = Lines(sock)
        assert reader.read()["error"]["code"] == protocol.OVERLOADED
        refusals += reader.at_eof()
    assert refusals == 100 - ss.MAX_CLIENTS


def test_accept_errors_are_not_fatal(harness: Callable[..., Harness]) -> None:
    """EMFILE on accept (out of descriptors): that service call goes on without it, accept
    is tried once per call (no spinning in the cycle's time), and the connection waiting in
    the backlog is accepted and served once accept works again."""
    h = harness()
    sock = h.client()  # waiting in the listener's backlog
    tries: list[int] = []

    class Failing:
        def accept(self) -> Any:
            tries.append(1)
            raise OSError(errno.EMFILE, "Too many open files")

    listener = h.server.listener
    h.server.listener = Failing()  # type: ignore[assignment]
    try:
        for _ in range(3):
            h.server.service(time.monotonic_ns() + 10**8)  # raises nothing
    finally:
        h.server.listener = listener
    assert len(tries) == 3 and h.server.clients == []
    sock.sendall(req(7))
    h.spin(lambda: h.server.requests == 1)
    assert len(h.server.clients) == 1
    assert Lines(sock).read() == {"jsonrpc": "2.0", "id": 7, "result": {"ok": 7}}


def test_deferred_and_notifications_are_not_answered(harness: Callable[..., Harness]) -> None:
    h = harness(lambda c, r: DEFERRED if r.method == "later" else r.id)
    sock = h.client()
    sock.sendall(req(1, "later") + b'{"jsonrpc":"2.0","method":"m"}\n' + req(2))
    h.spin(lambda: h.server.requests == 3)
    assert Lines(sock).read()["id"] == 2


# -- the real daemon ------------------------------------------------------------------------


class Daemons:
    """The module's daemon, started again after a test that left it unhealthy (that test
    fails; the next ones are not failed by it)."""

    def __init__(self, factory: pytest.TempPathFactory) -> None:
        self.factory = factory
        self.stack = contextlib.ExitStack()
        self.notes: list[str] = []
        self.current = self._start()

    def _start(self) -> Daemon:
        daemon = self.stack.enter_context(running_daemon(self.factory.mktemp("abuse")))
        daemon.notes = self.notes
        return daemon

    def restart(self) -> None:
        self.stack.close()
        self.stack = contextlib.ExitStack()
        self.notes.append("(the daemon was started again after an unhealthy test)")
        self.current = self._start()

    def close(self) -> None:
        self.stack.close()


@pytest.fixture(scope="module")
def daemons(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemons]:
    pool = Daemons(tmp_path_factory)
    try:
        yield pool
    finally:
        pool.close()
        print("\n" + "\n".join(pool.notes))


@pytest.fixture
def healthy(daemons: Daemons) -> Iterator[Daemon]:
    """The daemon; after the test it must still answer, hold, and not leak descriptors."""
    daemon = daemons.current
    yield daemon
    try:
        daemon.assert_fds_back()  # first: the test's connections are all closed (not
        daemon.assert_healthy()  # still counted against the client cap when we ask)
    except BaseException:
        daemons.restart()
        raise


def exchange(path: Path, data: bytes, timeout_s: float = 5.0) -> list[Any]:
    """Send ``data`` on a fresh connection and read back as many responses as the protocol
    says it must produce; then the connection must still work."""
    expected = expected_answers(data)
    with connect(path, timeout_s) as sock:
        sock.sendall(data)
        reader = Lines(sock)
        got: list[dict[str, Any]] = []
        while len(got) < len(expected):
            doc = reader.read()
            assert doc is not None, f"disconnected after {len(got)} of {len(expected)}"
            got.extend(flatten(doc))
        assert [(o["id"], kind(o)) for o in got] == expected
        sock.sendall(STATUS)
        assert reader.read()["result"]["state"] == "holding"  # still a working connection
    return got


def test_random_bytes(healthy: Daemon) -> None:
    rng = random.Random(6)
    chunks = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(200)]
    data = b"\n".join(chunks) + b"\n"
    got = exchange(healthy.path, data)
    assert got and {kind(o) for o in got} <= {protocol.PARSE_ERROR, protocol.INVALID_REQUEST}


def test_an_oversized_line_is_answered_then_disconnected(healthy: Daemon) -> None:
    with connect(healthy.path) as sock:
        sock.sendall(STATUS + b'{"jsonrpc":"2.0","id":1,"method":"' + b"x" * 70_000)
        reader = Lines(sock)
        assert reader.read()["result"]["state"] == "holding"
        doc = reader.read()
        assert doc["id"] is None and doc["error"]["code"] == protocol.INVALID_REQUEST
        assert reader.at_eof()
    pad = protocol.MAX_LINE_BYTES - len(
        b'{"jsonrpc":"2.0","id":2,"method":"status","params":{"p":""}}'
    )
    line = b'{"jsonrpc":"2.0","id":2,"method":"status","params":{"p":"' + b"p" * pad + b'"}}'
    assert len(line) == protocol.MAX_LINE_BYTES  # the longest line allowed: answered, kept
    got = exchange(healthy.path, line + b"\r\n")
    assert got[0]["error"]["code"] == protocol.INVALID_PARAMS


def test_a_slow_client_is_timed_out_while_others_are_served(healthy: Daemon) -> None:
    with connect(healthy.path, timeout_s=15) as slow:
        slow.sendall(b'{"jsonrpc": "2.0", "id": 1, ')
        started = time.monotonic()
        answered = 0
        slow.settimeout(0.25)
        reader = Lines(slow)
        doc = None
        while doc is None and time.monotonic() - started < 12:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                slow.send(b" ")  # a byte now and then: it never finishes its line
            assert healthy.status()["state"] == "holding"  # the others are served
            answered += 1
            with contextlib.suppress(TimeoutError):
                doc = reader.read()
        took = time.monotonic() - started
        assert doc is not None, "a line unfinished for 12 s was never timed out"
        assert doc["id"] is None and doc["error"]["code"] == protocol.INVALID_REQUEST
        assert "unfinished" in doc["error"]["message"]
        slow.settimeout(5)
        assert reader.at_eof()
    assert ss.LINE_TIMEOUT_S <= took < ss.LINE_TIMEOUT_S + 3
    healthy.notes.append(
        f"slow client: disconnected after {took:.2f} s; {answered} status meanwhile"
    )


def test_thousands_of_connections(healthy: Daemon) -> None:
    path = healthy.path
    started = time.monotonic()
    for i in range(2000):  # one after another: half ask, half just connect and go
        with connect(path) as sock:
            if i % 2:
                sock.sendall(STATUS)
                assert Lines(sock).read()["id"] == "s"
    sequential = time.monotonic() - started
    healthy.assert_fds_back()
    socks = []
    try:
        for _ in range(200):  # at once: the cap is 64 (some answered, the rest refused)
            sock = connect(path)
            socks.append(sock)
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                sock.sendall(STATUS)  # a refused one may be closed before it is sent
        kinds: dict[int | str, int] = {}
        for sock in socks:
            reader = Lines(sock)
            k = kind(reader.read())
            kinds[k] = kinds.get(k, 0) + 1
            if k == protocol.OVERLOADED:
                assert reader.at_eof()
        assert kinds == {"result": ss.MAX_CLIENTS, protocol.OVERLOADED: 200 - ss.MAX_CLIENTS}
        assert healthy.fds() <= healthy.fd_baseline + ss.MAX_CLIENTS
    finally:
        for sock in socks:
            sock.close()
    healthy.notes.append(
        f"connections: 2000 in sequence in {sequential:.2f} s; 200 at once: {kinds}"
    )


def test_invalid_utf8(healthy: Daemon) -> None:
    lines = [
        b'{"jsonrpc":"2.0","id":1,"method":"stat\xffus"}',
        b'{"jsonrpc":"2.0","id":2,"method":"\xc0\xafstatus"}',  # overlong "/"
        b'{"jsonrpc":"2.0","id":3,"method":"\xed\xa0\x80"}',  # an encoded surrogate
        b'{"jsonrpc":"2.0","id":"\xf4\x90\x80\x80","method":"status"}',  # beyond U+10FFFF
        b'\xef\xbb\xbf{"jsonrpc":"2.0","id":4,"method":"status"}',  # a BOM
        b'{"jsonrpc":"2.0","id":5,"method":"status","params":{"\xe2\x82":1}}',  # truncated
    ]
    got = exchange(healthy.path, b"\n".join(lines) + b"\n")
    assert [kind(o) for o in got] == [protocol.PARSE_ERROR] * len(lines)
    assert all(o["id"] is None for o in got)
    # escapes are another matter: a lone surrogate is valid JSON text, echoed as sent
    got = exchange(
        healthy.path, b'{"jsonrpc":"2.0","id":"\\ud800\\u00e9","method":"st\\u00e4tus"}\n'
    )
    assert got[0]["id"] == "\ud800é" and kind(got[0]) == protocol.METHOD_NOT_FOUND


def test_deep_nesting(healthy: Daemon) -> None:
    d = protocol.MAX_DEPTH
    params = "{" + '"a":{' * (d - 2) + "}" * (d - 2) + "}"
    lines = [
        b"[" * (d + 1) + b"]" * (d + 1),
        b"[" * 30_000 + b"]" * 30_000,
        b"{" * 60_000,  # unterminated, within the line limit
        b'{"jsonrpc":"2.0","id":1,"method":"status","params":' + params.encode() + b"}",
        b'{"jsonrpc":"2.0","id":2,"method":"status","params":{"a":' + b"[" * d + b"]" * d + b"}}",
        b"[" * d + b"]" * d,
    ]
    got = exchange(healthy.path, b"\n".join(lines) + b"\n")
    kinds = [kind(o) for o in got]
    assert kinds[:3] == [protocol.PARSE_ERROR] * 3
    assert kinds[3:] == [protocol.INVALID_PARAMS, protocol.PARSE_ERROR, protocol.INVALID_REQUEST]


def test_nan_infinity_and_odd_numbers(healthy: Daemon) -> None:
    def sub(value: str, i: int) -> bytes:
        return (
            f'{{"jsonrpc":"2.0","id":{i},"method":"subscribe","params":{{"rate_hz":{value}}}}}'
        ).encode()

    parse = ["NaN", "Infinity", "-Infinity", "nan", "inf", "1" + "0" * 5000, "0x10", "+1", ".5"]
    invalid = ["1e400", "-1e400", "-0.0", "0", "1e-400", "10" + "0" * 400, "true", '"10"', "[10]"]
    lines = [sub(v, i) for i, v in enumerate(parse + invalid)]
    lines += [
        b'{"jsonrpc":"2.0","id":' + b"9" * 400 + b',"method":"fly"}',  # a huge id, echoed
        b'{"jsonrpc":"2.0","id":-0.0,"method":"status"}',  # a float id
        b'{"jsonrpc":"2.0","id":1e400,"method":"status"}',
        b'{"jsonrpc":"2.0","id":2,"method":"wait","params":{"until":"idle","timeout":-0.0}}',
        b'{"jsonrpc":"2.0","id":3,"method":"move","params":{"position":1e400}}',
        b'{"jsonrpc":"2.0","id":4,"method":"set_position","params":{"position":-Infinity}}',
    ]
    got = exchange(healthy.path, b"\n".join(lines) + b"\n")
    kinds = [kind(o) for o in got]
    assert kinds[: len(parse)] == [protocol.PARSE_ERROR] * len(parse)
    assert kinds[len(parse) : len(parse) + len(invalid)] == [protocol.INVALID_PARAMS] * len(invalid)
    assert got[len(parse) + len(invalid)]["id"] == int("9" * 400)


def test_half_closed_and_vanishing_clients(healthy: Daemon) -> None:
    path = healthy.path
    with connect(path) as sock:  # shut down writing: the answers still come, then EOF
        sock.sendall(STATUS * 3 + b'{"jsonrpc":"2.0","id":"w","method":"wait",'
                     b'"params":{"until":"idle","timeout":1}}\n')  # fmt: skip
        sock.shutdown(socket.SHUT_WR)
        reader = Lines(sock)
        assert [reader.read()["id"] for _ in range(3)] == ["s"] * 3
        reader.read()  # the wait: answered, or dropped with the connection; never hangs
        assert reader.at_eof()
    with connect(path) as sock:  # shut down reading, keep sending
        sock.shutdown(socket.SHUT_RD)
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            for _ in range(50):
                sock.sendall(STATUS * 20)
    for _ in range(20):  # ask, then vanish before the answer
        with connect(path) as sock:
            sock.sendall(STATUS * 100)
    with connect(path) as sock:  # half a line, then EOF
        sock.sendall(b'{"jsonrpc":"2.0","id":1,"meth')
        sock.shutdown(socket.SHUT_WR)
        assert Lines(sock).at_eof()


def test_a_flood_of_tiny_lines_is_answered_within_the_budget(healthy: Daemon) -> None:
    """Regression: 21 000 lines in one write used to be dispatched in one go between two
    cycles (~200 deadlines skipped); now they are answered a few per cycle."""
    before = healthy.status()["cycle"]
    data = b"{}\n" * 21_000
    with connect(healthy.path, timeout_s=10) as sock:
        got: list[bytes] = []
        reader = threading.Thread(target=lambda: got.extend(_read_lines(sock, 21_000)))
        reader.start()
        sock.sendall(data)
        reader.join(timeout=30)
    assert len(got) == 21_000
    assert all(b'"code":-32600' in line for line in got)
    after = healthy.status()["cycle"]
    skipped = after["skipped"] - before["skipped"]
    healthy.notes.append(f"flood of 21000 lines: {skipped} deadlines skipped meanwhile")


def _read_lines(sock: socket.socket, n: int) -> list[bytes]:
    reader = Lines(sock)
    out: list[bytes] = []
    with contextlib.suppress(TimeoutError):
        while len(out) < n and (line := reader.readline()):
            out.append(line)
    return out


def test_a_client_that_never_reads_is_disconnected(healthy: Daemon) -> None:
    rss_before = _rss_kib(healthy.pid)
    before = healthy.status()["cycle"]
    with connect(healthy.path, timeout_s=0.5) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sent = 0
        outcome = "still connected after 15 s"
        started = time.monotonic()
        while time.monotonic() - started < 15:
            try:
                sock.sendall(STATUS * 100)
                sent += 100
            except (BrokenPipeError, ConnectionResetError) as exc:
                outcome = type(exc).__name__
                break
            except TimeoutError:
                assert healthy.status()["state"] == "holding"  # it is not reading us either
        took = time.monotonic() - started
        if outcome.startswith("still"):  # the send side never failed: look for EOF
            sock.settimeout(5)
            received = 0
            while data := _recv(sock):
                received += len(data)
            outcome = f"EOF after {received} bytes"
            assert received <= ss.MAX_OUTPUT_BYTES + (1 << 20)
    after = healthy.status()["cycle"]
    rss_after = _rss_kib(healthy.pid)
    assert rss_after - rss_before < 64 * 1024  # bounded: not the 1 GB of answers it asked for
    healthy.notes.append(
        f"non-reader: {sent} requests sent, {outcome} after {took:.2f} s; RSS "
        f"{rss_before} -> {rss_after} KiB; {after['skipped'] - before['skipped']} skipped"
    )


def _recv(sock: socket.socket) -> bytes:
    try:
        return sock.recv(1 << 16)
    except (ConnectionResetError, TimeoutError):
        return b""


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def test_a_wait_notification_is_not_answered(healthy: Daemon) -> None:
    """JSON-RPC: a notification is never answered, ``wait`` included (it once registered
    a waiter anyway, answered with id null)."""
    with connect(healthy.path, timeout_s=0.5) as sock:
        sock.sendall(b'{"jsonrpc":"2.0","method":"wait","params":{"until":"idle","timeout":1}}\n')
        time.sleep(0.2)
        sock.sendall(STATUS)
        assert Lines(sock).read()["id"] == "s"


# -- framing: the fast LineBuffer.feed against the loop it replaced -------------------------


class ReferenceLineBuffer:
    """LineBuffer.feed as it was (a Python loop over the lines, ~16 ms for 64 KiB of short
    lines: longer than a cycle, in one piece): the oracle for the fast one."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.pending = bytearray()
        self.discarding = False

    def feed(self, data: bytes) -> list[bytes | LineTooLong]:
        out: list[bytes | LineTooLong] = []
        start = 0
        while (end := data.find(b"\n", start)) >= 0:
            if self.discarding:
                self.discarding = False
            else:
                pending = self.pending
                last = data[end - 1] if end > start else (pending[-1] if pending else -1)
                cr = last == 0x0D
                if len(pending) + end - start - cr > self.limit:
                    out.append(LineTooLong(self.limit))
                    pending.clear()
                else:
                    line = bytes(pending) + data[start:end]
                    pending.clear()
                    if cr:
                        line = line[:-1]
                    if line.strip():
                        out.append(line)
            start = end + 1
        if not self.discarding and start < len(data):
            size = len(self.pending) + len(data) - start
            if size > self.limit + 1 or (size == self.limit + 1 and data[-1] != 0x0D):
                out.append(LineTooLong(self.limit))
                self.pending.clear()
                self.discarding = True
            else:
                self.pending += data[start:]
        return out


@settings(max_examples=600, derandomize=True, deadline=None, database=None)
@given(
    stream=st.lists(
        st.sampled_from([b"\n", b"\r", b"\r\n", b" ", b"\t", b"x", b"{}", b"ab\rc", b"\xff"])
        | st.binary(max_size=12),
        max_size=40,
    ).map(b"".join),
    cuts=st.lists(st.integers(min_value=0, max_value=200), max_size=8),
    limit=st.sampled_from([1, 2, 3, 5, 8, 13, 64, protocol.MAX_LINE_BYTES]),
)
def test_fast_feed_frames_exactly_like_the_loop(stream: bytes, cuts: list[int], limit: int) -> None:
    fast, ref = LineBuffer(limit), ReferenceLineBuffer(limit)
    edges = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    for a, b in itertools.pairwise(edges):
        assert fast.feed(stream[a:b]) == ref.feed(stream[a:b])
        assert fast.pending_bytes == len(ref.pending)


@settings(max_examples=200, derandomize=True, deadline=None, database=None)
@given(
    rid=st.none() | st.integers() | st.text(),
    result=st.recursive(
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats(allow_nan=False, allow_infinity=False)
        | st.text(),
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(), inner, max_size=3),
        max_leaves=8,
    ),
)
def test_an_encoded_result_is_answered_byte_for_byte_the_same(rid: Any, result: Any) -> None:
    """``protocol.Encoded``: a result encoded once (status, shared by every request of a
    cycle) gives the very line ``response`` would have made."""
    assert protocol.response(rid, protocol.Encoded.of(result)) == protocol.response(rid, result)


def test_nesting_depth_agrees_with_the_old_scan_on_json() -> None:
    """The C-speed depth (split on quotes, escapes removed first) against the regular
    expression scan it replaced, on JSON texts with brackets, quotes and backslashes in
    their strings, and on bracket soup without strings."""
    import re

    string = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)
    not_bracket = re.compile(r"[^\[\]{}]+")
    delta = {"[": 1, "{": 1, "]": -1, "}": -1}

    def old(text: str) -> int:
        brackets = not_bracket.sub("", string.sub("", text))
        return max(itertools.accumulate(map(delta.__getitem__, brackets)), default=0)

    rng = random.Random(7)
    pieces = ['"', "\\", "[", "]", "{", "}", "a", "é", "\\\\", '\\"']
    for _ in range(3000):
        doc: Any = "".join(rng.choice(pieces) for _ in range(rng.randrange(8)))
        for _ in range(rng.randrange(6)):
            doc = rng.choice([[doc], {"k" + rng.choice(pieces): doc}, [doc, 1, "]"]])
        text = json.dumps(doc, ensure_ascii=rng.random() < 0.5)
        assert protocol.nesting_depth(text) == old(text) == protocol.nesting_depth(text.encode())
        soup = "".join(rng.choice("[]{}x,") for _ in range(rng.randrange(600)))
        assert protocol.nesting_depth(soup) == old(soup)


def _bench_load() -> Any:
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "bench" / "bench_load.py"
    spec = importlib.util.spec_from_file_location("bench_load", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_load", module)
    spec.loader.exec_module(module)
    return module


def test_under_load_nothing_acknowledged_is_lost(healthy: Daemon) -> None:
    """bench/bench_load.py's load, shortened: 50 connections polling status at 100 Hz for
    3 s; every request answered exactly once, in order, on its connection (nothing timed:
    the figures are the benchmark's)."""
    before = healthy.status()["cycle"]
    result = _bench_load().load(healthy.path, 3.0, 50, 100.0)
    after = healthy.status()["cycle"]
    assert result.failed_clients == 0
    # that the load was real, not how fast the host served it (a loaded VM made 3893 of
    # the 15000 polls one run, and a throughput bound is the benchmark's): ten per client
    assert result.sent >= 50 * 10
    assert result.answered == result.sent and result.wrong == 0 and result.extra == 0
    assert result.nothing_lost
    healthy.notes.append(
        f"load 50 x 100 Hz, 3 s: {result.requests_per_s:.0f} requests/s, latency p50 "
        f"{result.latency_p50_ms:.2f} ms p99 {result.latency_p99_ms:.2f} ms max "
        f"{result.latency_max_ms:.2f} ms; {after['skipped'] - before['skipped']} skipped"
    )


def test_a_cycle_that_always_overruns_still_gets_requests_in(
    harness: Callable[..., Harness],
) -> None:
    """Regression: called past its deadline every time (the cycle overrunning: 20
    subscribers at 1 kHz did it), the server read nothing, ever; now every MAX_STARVED
    calls it serves briefly anyway, so a stop or an unsubscribe still gets in."""
    h = harness()
    sock = h.client()
    h.spin(lambda: bool(h.server.clients))
    sock.sendall(req("unsubscribe"))
    late = 0
    while not h.server.requests:
        h.server.service(time.monotonic_ns() - 1)  # always too late
        late += 1
        assert late <= 3 * ss.MAX_STARVED
        time.sleep(0.0002)
    assert late >= ss.MAX_STARVED
    assert Lines(sock).read()["result"] == {"ok": "unsubscribe"}


def test_a_costly_line_put_off_does_not_hold_up_the_others(
    harness: Callable[..., Harness], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A 30 kB line (budgeted ~0.7 ms) does not start with 0.3 ms left: it waits for a
    fuller window, first in line, while a short request of another client is answered.
    The server's clock stands still here, so that each window is exactly what it is given
    (on the wall clock a host that preempts the test eats the 0.3 ms windows)."""
    frozen_ns = time.monotonic_ns()
    monkeypatch.setattr(ss, "time", SimpleNamespace(monotonic_ns=lambda: frozen_ns))
    calls: list[Any] = []

    def record(client: Client, r: Request) -> Any:
        calls.append(r.id)
        return r.id

    h = harness(record)
    costly, cheap = h.client(), h.client()
    h.spin(lambda: len(h.server.clients) == 2)
    pad = "p" * 30_000
    costly.sendall(json.dumps({"jsonrpc": "2.0", "id": "costly", "method": "m",
                               "params": {"pad": pad}}).encode() + b"\n")  # fmt: skip
    for _ in range(20):  # read 8 KiB at a time, then framed, then put off
        h.server.service(frozen_ns + 300_000)
        if any(c.deferred for c in h.server.clients):
            break
    assert calls == [] and sum(c.deferred for c in h.server.clients) == 1
    cheap.sendall(req("cheap"))
    h.server.service(frozen_ns + 300_000)
    assert calls == ["cheap"]
    h.server.service(frozen_ns + 10**9)  # a full window: its turn
    assert calls == ["cheap", "costly"]
    assert Lines(costly).read()["id"] == "costly" and Lines(cheap).read()["id"] == "cheap"
