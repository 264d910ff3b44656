"""The command socket: a non-blocking Unix stream server, serviced between cycles.

Everything happens in the cycle's thread, inside a time budget: ``service`` accepts,
reads what is there, frames lines (``protocol.LineBuffer``), hands each request to the
dispatcher and queues the answers; nothing a client does can block the cycle.

The budget is kept one request at a time: framed lines wait in their client's queue and
are parsed and dispatched one request (a batch: one element) per turn, the clients with
work taking turns, while the next turn's estimated cost (what a request has been costing,
plus :data:`PARSE_NS_PER_BYTE` per byte of a line to parse) fits before ``deadline_ns``;
what is left waits for the next cycle. A cycle that always overruns still gets a request
in every :data:`MAX_STARVED` cycles. A client is read from only when its queue is empty,
so what the daemon holds for one client is bounded (one read of :data:`READ_CHUNK` bytes
of lines, one partial line, at most :data:`MAX_OUTPUT_BYTES` of answers) and a fast
sender is slowed by its own socket.

Disconnections: a client that does not read its answers (more than
:data:`MAX_OUTPUT_BYTES` pending) is dropped at once; an oversized line is answered, then
the connection closed; a line left unfinished for ``line_timeout_s`` is answered with an
error, then the connection closed; a client that shuts down its sending side (EOF) still
gets the answers to what it sent, then is closed. A closing connection whose peer does not
take its last answers is closed after ``linger_s`` anyway.

Eviction: when :data:`MAX_CLIENTS` are connected, a new connection takes the place of the
one idle longest, if that one has been silent (no bytes from it) for ``idle_evict_s`` and
holds nothing: no subscription, no request queued, being answered or deferred (a ``wait``),
no unfinished line, no pending output. It gets an OVERLOADED notice and is closed. So idle
connections (a leaky client library, a local process holding them on purpose) cannot lock
the operators out; only when none qualifies is the new connection refused (OVERLOADED).
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import selectors
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from dmcd.server import protocol
from dmcd.server.protocol import ErrorResponse, LineBuffer, LineTooLong, Request, RpcError

MAX_CLIENTS = 64
MAX_OUTPUT_BYTES = 1 << 20
READ_CHUNK = 8192
"""Bytes read from a client at a time (and only when its earlier lines are answered):
framing them takes a fraction of a cycle whatever they hold."""
LISTEN_BACKLOG = 128
"""Connections the kernel queues before ``accept``; beyond it a client's connect waits
(or fails with EAGAIN when non-blocking)."""
MAX_ACCEPTS = 64
"""Most connections accepted (or refused) in one ``service``."""
REQUEST_NS = 100_000
"""First estimate of one request's cost, then learnt (``status`` in the running daemon:
~100 µs with its reading and encoding on the 2-core dev VM, ~40 µs in a benchmark loop)."""
MIN_REQUEST_NS = 10_000
MAX_REQUEST_NS = 500_000
FULL_BUDGET_NS = 500_000
"""A turn too costly for the time left still runs if this much is left (early in a cycle)."""
MAX_DEFERRED = 10
"""...or once it has been put off this many times (a cycle that is always late)."""
PARSE_NS_PER_BYTE = 20
"""Budget for parsing, per byte of the line (measured: 4-6 ns for brackets, ~20 for numbers)."""
MAX_STARVED = 50
"""Calls past their deadline in a row after which one serves anyway (50 ms at 1 kHz)."""
STARVED_BUDGET_NS = 100_000
"""What such a call gets: room for about one request."""
LINE_TIMEOUT_S = 5.0
"""A request line begun but not finished (no newline) for this long ends the connection."""
LINGER_S = 2.0
"""A closing connection whose peer does not take its last answers is closed after this."""
FLUSH_MIN_NS = 60_000
"""Each service sends for at least this long, past its deadline if need be (~15 sends)."""
IDLE_EVICT_S = 10.0
"""When full, a connection silent this long (and holding nothing) makes room for a new one:
long enough for an operator's pause between requests on an open connection."""
_RESPONSE_HEAD = b'{"jsonrpc":"2.0","id":'
"""How every response line ``protocol`` encodes begins (notifications have no id)."""

Dispatch = Callable[["Client", Request], Any]
"""Answers one request: a result, or raises RpcError; DEFERRED means "answered later"."""

DEFERRED = object()


@dataclass(eq=False)
class _Batch:
    """A batch being answered, one element per turn."""

    items: deque[Request | ErrorResponse]
    answers: list[bytes] = field(default_factory=list)


@dataclass(eq=False)
class Client:
    """One connection: its framing, its queued lines, its pending output, its subscription."""

    sock: socket.socket
    lines: LineBuffer = field(default_factory=LineBuffer)
    out: bytearray = field(default_factory=bytearray)
    closing: bool = False
    subscription: dict[str, Any] | None = None
    next_notify_cycle: float = 0.0
    """The daemon's cycle from which its next telemetry notification is due."""
    queue: deque[bytes | LineTooLong] = field(default_factory=deque)
    """Framed lines not yet answered (read only when empty)."""
    batch: _Batch | None = None
    eof: bool = False
    """The peer has shut down its sending side: answer what is queued, then close."""
    overflowed: bool = False
    """It did not read its answers: dropped without flushing."""
    closed: bool = False
    line_started_ns: int = 0
    """When the unfinished line in ``lines`` began (0: none pending)."""
    deferred: int = 0
    """Times its next turn was put off as too costly for the time left."""
    closing_since_ns: int = 0
    last_recv_ns: int = 0
    """When bytes last came from it (or it connected): how long it has been idle."""
    awaiting: int = 0
    """Requests answered DEFERRED whose answers have not been sent yet (a ``wait``)."""

    def send(self, line: bytes) -> None:
        """Queue a line for it from outside a turn: a deferred answer, telemetry."""
        if self.awaiting and line.startswith(_RESPONSE_HEAD):
            self.awaiting -= 1  # a response sent outside of a turn answers a deferred request
        self.put(line)

    def put(self, line: bytes) -> None:
        """Queue a line for it (the server's own answers)."""
        if self.overflowed:
            return
        if len(self.out) + len(line) > MAX_OUTPUT_BYTES:
            # it does not read: drop it rather than hold memory (and never half a line)
            self.overflowed = True
            self.close_soon()
            return
        self.out += line

    def close_soon(self) -> None:
        """No more requests from this client: flush what is queued for it, then close."""
        if not self.closing:
            self.closing = True
            self.closing_since_ns = time.monotonic_ns()
        self.queue.clear()
        self.batch = None

    @property
    def has_work(self) -> bool:
        return not self.closing and (self.batch is not None or bool(self.queue))


class SocketServer:
    """Unix-socket JSON-RPC server; ``service`` is called between cycles."""

    def __init__(
        self,
        path: str,
        dispatch: Dispatch,
        mode: int = 0o660,
        *,
        line_timeout_s: float = LINE_TIMEOUT_S,
        linger_s: float = LINGER_S,
        idle_evict_s: float = IDLE_EVICT_S,
    ) -> None:
        if not 0 < idle_evict_s < math.inf:  # NaN too
            raise ValueError(
                f"idle_evict_s must be a positive number of seconds, not {idle_evict_s!r}"
            )
        self.path = path
        self.dispatch = dispatch
        self.line_timeout_ns = int(line_timeout_s * 1e9)
        self.linger_ns = int(linger_s * 1e9)
        self.idle_evict_ns = int(idle_evict_s * 1e9)
        with contextlib.suppress(FileNotFoundError):
            if os.path.exists(path) and not _is_socket(path):
                raise OSError(errno.EEXIST, f"{path} exists and is not a socket")
            os.unlink(path)
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        os.chmod(path, mode)
        self.listener.listen(LISTEN_BACKLOG)
        self.listener.setblocking(False)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.clients: list[Client] = []
        self.ready: deque[Client] = deque()
        self.flush_from = 0  # the client whose output is sent first in the next service
        """Clients with queued work, in turn."""
        self.request_ns = REQUEST_NS
        """What a request costs here: a moving average."""
        self.starved = 0
        """Calls in a row that came past their deadline."""
        self.requests = 0
        self.refused = 0
        self.evicted = 0
        """Idle connections closed to make room for a new one."""
        self.timed_out = 0
        self.dropped = 0

    def service(self, deadline_ns: int) -> None:
        """Do what is ready until ``deadline_ns`` (time.monotonic_ns); never blocks.

        Called past its deadline it only flushes; but after :data:`MAX_STARVED` such calls
        in a row (a cycle that always overruns: too much telemetry, say) it serves for
        :data:`STARVED_BUDGET_NS` anyway, so that a stop or an unsubscribe still gets in."""
        force = False
        if time.monotonic_ns() > deadline_ns:
            self.starved += 1
            if self.starved >= MAX_STARVED:
                deadline_ns = time.monotonic_ns() + STARVED_BUDGET_NS
                force = True
        if time.monotonic_ns() <= deadline_ns:
            self.starved = 0
        for key, _ in self.selector.select(timeout=0):
            if time.monotonic_ns() > deadline_ns:
                break
            if key.data is None:
                self._accept(deadline_ns)
            else:
                client: Client = key.data
                if client.closed:  # evicted by an accept earlier in this loop
                    continue
                if not client.queue and client.batch is None and not client.closing:
                    self._read(client)
        self._work(deadline_ns, force)
        self._flush_all(deadline_ns)

    def _flush_all(self, deadline_ns: int) -> None:
        """Send what is queued, round-robin from where the last call stopped: sends (a
        syscall each, ~4 µs: 64 subscribers at 1 kHz would take a quarter of the cycle)
        until ``deadline_ns`` or for :data:`FLUSH_MIN_NS`, whichever is later, so that
        answers go out even after a full window and every client progresses; the cheap
        checks (overflow, line timeout, linger) for every client."""
        clients = list(self.clients)
        n = len(clients)
        if not n:
            return
        first = self.flush_from % n
        now = time.monotonic_ns()
        deadline_ns = max(deadline_ns, now + FLUSH_MIN_NS)
        sent = False
        stopped = -1  # the first client left unsent: first in the next call
        for i in range(n):
            index = (first + i) % n
            client = clients[index]
            if client.out and stopped < 0 and sent and time.monotonic_ns() > deadline_ns:
                stopped = index
            may_send = stopped < 0
            sent = sent or (may_send and bool(client.out))
            self._flush(client, now, may_send)
        self.flush_from = stopped if stopped >= 0 else first

    # -- accepting and reading ------------------------------------------------------------

    def _accept(self, deadline_ns: int) -> None:
        evictable = True  # until a scan finds none: none qualifies later in this call either
        for _ in range(MAX_ACCEPTS):
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # EMFILE, ECONNABORTED...: try again next cycle, never fatal
                return
            now_ns = time.monotonic_ns()
            if len(self.clients) >= MAX_CLIENTS and evictable:
                evictable = self._evict_idle(now_ns)
            if len(self.clients) >= MAX_CLIENTS:
                self.refused += 1
                sock.setblocking(False)
                with contextlib.suppress(OSError):
                    sock.send(protocol.error_response(
                        None, RpcError(protocol.OVERLOADED, f"too many clients ({MAX_CLIENTS})")
                    ))  # fmt: skip
                sock.close()
            else:
                sock.setblocking(False)
                client = Client(sock, last_recv_ns=now_ns)
                self.clients.append(client)
                self.selector.register(sock, selectors.EVENT_READ, client)
            if time.monotonic_ns() > deadline_ns:
                return

    def _evict_idle(self, now_ns: int) -> bool:
        """Close the connection idle longest if it qualifies (see the module's docstring),
        to make room for a new one: one pass over the clients, no allocation. False when
        none qualifies: the rest of this call's newcomers are refused without a pass."""
        victim: Client | None = None
        oldest_ns = now_ns - self.idle_evict_ns + 1  # silent for idle_evict_ns at least
        for client in self.clients:
            if (
                client.last_recv_ns < oldest_ns
                and client.subscription is None
                and not client.closing  # it is closed anyway once its answers are out
                and client.batch is None
                and not client.queue
                and not client.out
                and not client.awaiting
                and client.lines.pending_bytes == 0
            ):
                victim = client
                oldest_ns = client.last_recv_ns
        if victim is None:
            return False
        try:
            # bytes may have come since select (not read yet this cycle): then it is not idle
            peeked = victim.sock.recv(1, socket.MSG_PEEK)
        except (BlockingIOError, InterruptedError):
            peeked = b""  # nothing: idle indeed
        except OSError:
            peeked = b""  # broken: closing it is all that is left
        if peeked:
            victim.last_recv_ns = now_ns  # it is read this cycle or the next: refuse this one
            return True
        idle_ns = now_ns - victim.last_recv_ns
        with contextlib.suppress(OSError):  # best effort: its socket buffer may be full
            victim.sock.send(protocol.error_response(None, RpcError(
                protocol.OVERLOADED,
                f"closed after {idle_ns / 1e9:.1f} s idle to make room for a new client",
            )))  # fmt: skip
        self.evicted += 1
        self.close_client(victim)
        return True

    def _read(self, client: Client) -> None:
        try:
            data = client.sock.recv(READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.close_client(client)
            return
        if not data:
            # EOF: the peer sends no more (it may still read); an unfinished line is dropped
            client.eof = True
            with contextlib.suppress(KeyError, ValueError):
                self.selector.unregister(client.sock)
            client.line_started_ns = 0
            if not client.has_work:
                client.close_soon()
            return
        now_ns = time.monotonic_ns()
        client.last_recv_ns = now_ns
        lines = client.lines.feed(data)
        if client.lines.pending_bytes == 0:
            client.line_started_ns = 0
        elif lines or not client.line_started_ns:
            client.line_started_ns = now_ns
        if lines:
            client.queue.extend(lines)
            self.ready.append(client)

    # -- answering ------------------------------------------------------------------------

    def _work(self, deadline_ns: int, force: bool = False) -> None:
        """Answer queued requests, one per client in turn, while the estimated cost of the
        next one fits before ``deadline_ns``. The first one of a call that does not fit
        runs anyway if :data:`FULL_BUDGET_NS` are left (a line too costly for any budget
        still gets its turn, early in a cycle), or once it has been put off
        :data:`MAX_DEFERRED` times; put off, it is first in the next call, and the others
        are served meanwhile while they fit. The cost of a request is learnt (a moving average of
        what short ones took here: cold caches between cycles make it several times what a
        benchmark loop shows); parsing is budgeted per byte. ``force``: the first one runs
        whatever it costs (a starved call)."""
        ready = self.ready
        first = True
        put_off: Client | None = None  # first again next call; the others may fit now
        while ready:
            client = ready[0]
            if client.closed or not client.has_work:
                ready.popleft()
                continue
            size = _parse_bytes(client)
            started = time.monotonic_ns()
            left = deadline_ns - started
            if self.request_ns + PARSE_NS_PER_BYTE * size > left and not (first and force):
                if not first or left <= 0:
                    break
                if left < FULL_BUDGET_NS and client.deferred < MAX_DEFERRED:
                    client.deferred += 1  # too costly for what is left
                    put_off = ready.popleft()
                    first = False
                    continue
            first = False
            client.deferred = 0
            ready.popleft()
            self._step(client)
            if size < 1024:  # what a request costs (a long line: its parsing dominates)
                spent = time.monotonic_ns() - started
                self.request_ns = min(max(self.request_ns + (spent - self.request_ns) // 8,
                                          MIN_REQUEST_NS), MAX_REQUEST_NS)  # fmt: skip
            if client.has_work:
                ready.append(client)
            elif client.eof:
                client.close_soon()
            elif client.line_started_ns:
                client.line_started_ns = time.monotonic_ns()  # its clock runs from now
        if put_off is not None:
            ready.appendleft(put_off)

    def _step(self, client: Client) -> None:
        """One turn: one request, or one element of a batch."""
        batch = client.batch
        if batch is None:
            line = client.queue.popleft()
            if isinstance(line, LineTooLong):
                client.put(line.response().to_bytes())
                client.close_soon()  # an oversized line: answer and disconnect
                return
            parsed = protocol.parse_line(line)
            if not isinstance(parsed, list):
                answer = self._answer(client, parsed)
                if answer:
                    client.put(answer)
                return
            batch = client.batch = _Batch(deque(parsed))
        batch.answers.append(self._answer(client, batch.items.popleft()))
        if not batch.items:
            client.batch = None
            client.put(protocol.batch_response(batch.answers))

    def _answer(self, client: Client, item: Request | ErrorResponse) -> bytes:
        """The response line to one request (b"" for none: a notification, a deferral)."""
        if isinstance(item, ErrorResponse):
            return item.to_bytes()
        self.requests += 1
        try:
            result = self.dispatch(client, item)
        except RpcError as exc:
            return b"" if item.is_notification else protocol.error_response(item.id, exc)
        except Exception as exc:  # a bug: answered, never fatal to the cycle
            if item.is_notification:
                return b""
            return protocol.error_response(
                item.id, RpcError(protocol.INTERNAL_ERROR, f"internal error: {exc!r}")
            )
        if result is DEFERRED:
            if not item.is_notification:
                client.awaiting += 1  # answered later (client.send): not idle meanwhile
            return b""
        if item.is_notification:
            return b""
        try:
            return protocol.response(item.id, result)
        except (TypeError, ValueError) as exc:
            return protocol.error_response(
                item.id, RpcError(protocol.INTERNAL_ERROR, f"unencodable result: {exc}")
            )

    # -- writing and closing --------------------------------------------------------------

    def _flush(self, client: Client, now_ns: int, may_send: bool = True) -> None:
        if client.overflowed:
            self.dropped += 1
            self.close_client(client)
            return
        if (
            client.line_started_ns
            and not client.closing
            and not client.has_work
            and now_ns - client.line_started_ns > self.line_timeout_ns
        ):
            self.timed_out += 1
            client.put(protocol.error_response(None, RpcError(
                protocol.INVALID_REQUEST,
                f"request line unfinished (no newline) for {self.line_timeout_ns / 1e9:g} s",
            )))  # fmt: skip
            client.close_soon()
        if client.out and may_send:
            try:
                sent = client.sock.send(client.out)
                del client.out[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self.close_client(client)
                return
        if client.closing and (not client.out or now_ns - client.closing_since_ns > self.linger_ns):
            self.close_client(client)

    def close_client(self, client: Client) -> None:
        client.closed = True
        client.queue.clear()
        client.batch = None
        if client in self.clients:
            self.clients.remove(client)
            with contextlib.suppress(KeyError, ValueError):
                self.selector.unregister(client.sock)
        with contextlib.suppress(OSError):
            client.sock.close()

    def close(self) -> None:
        now = time.monotonic_ns()
        for client in list(self.clients):
            self._flush(client, now)
            self.close_client(client)
        with contextlib.suppress(KeyError, ValueError):
            self.selector.unregister(self.listener)
        self.listener.close()
        self.selector.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)


def _parse_bytes(client: Client) -> int:
    """Bytes to parse in the client's next turn (0: an element of a batch parsed before)."""
    if client.batch is not None or not client.queue:
        return 0
    line = client.queue[0]
    return len(line) if isinstance(line, bytes) else 0


def _is_socket(path: str) -> bool:
    import stat

    return stat.S_ISSOCK(os.stat(path).st_mode)
