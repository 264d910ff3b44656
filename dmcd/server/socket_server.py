"""The command socket: a non-blocking Unix stream server, serviced between cycles.

Everything happens in the cycle's thread, inside a time budget: ``service`` accepts,
reads what is there, frames lines (``protocol.LineBuffer``), hands each request to the
dispatcher and queues the answers; nothing a client does can block the cycle. Output is
bounded per client: a client that does not read its answers is disconnected.
"""

from __future__ import annotations

import contextlib
import errno
import os
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from dmcd.server import protocol
from dmcd.server.protocol import LineBuffer, LineTooLong, Request, RpcError

MAX_CLIENTS = 64
MAX_OUTPUT_BYTES = 1 << 20
READ_CHUNK = 65536

Dispatch = Callable[["Client", Request], Any]
"""Answers one request: a result, or raises RpcError; DEFERRED means "answered later"."""

DEFERRED = object()


@dataclass(eq=False)
class Client:
    """One connection: its framing, its pending output, its subscription."""

    sock: socket.socket
    lines: LineBuffer = field(default_factory=LineBuffer)
    out: bytearray = field(default_factory=bytearray)
    closing: bool = False
    subscription: dict[str, Any] | None = None
    next_notify_ns: int = 0

    def send(self, line: bytes) -> None:
        if len(self.out) + len(line) > MAX_OUTPUT_BYTES:
            self.closing = True  # it does not read: drop it rather than hold memory
            return
        self.out += line


class SocketServer:
    """Unix-socket JSON-RPC server; ``service`` is called between cycles."""

    def __init__(self, path: str, dispatch: Dispatch, mode: int = 0o660) -> None:
        self.path = path
        self.dispatch = dispatch
        with contextlib.suppress(FileNotFoundError):
            if os.path.exists(path) and not _is_socket(path):
                raise OSError(errno.EEXIST, f"{path} exists and is not a socket")
            os.unlink(path)
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        os.chmod(path, mode)
        self.listener.listen(16)
        self.listener.setblocking(False)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, None)
        self.clients: list[Client] = []
        self.requests = 0
        self.refused = 0

    def service(self, deadline_ns: int) -> None:
        """Do what is ready until ``deadline_ns`` (time.monotonic_ns); never blocks."""
        for key, _ in self.selector.select(timeout=0):
            if time.monotonic_ns() > deadline_ns:
                break
            if key.data is None:
                self._accept()
            else:
                self._read(key.data)
        for client in list(self.clients):
            self._flush(client)

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if len(self.clients) >= MAX_CLIENTS:
            self.refused += 1
            with contextlib.suppress(OSError):
                sock.sendall(protocol.error_response(
                    None, RpcError(protocol.OVERLOADED, f"too many clients ({MAX_CLIENTS})")
                ))  # fmt: skip
            sock.close()
            return
        sock.setblocking(False)
        client = Client(sock)
        self.clients.append(client)
        self.selector.register(sock, selectors.EVENT_READ, client)

    def _read(self, client: Client) -> None:
        try:
            data = client.sock.recv(READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self.close_client(client)
            return
        for line in client.lines.feed(data):
            if isinstance(line, LineTooLong):
                client.send(line.response().to_bytes())
                client.closing = True  # an oversized line: answer and disconnect
                break
            self._handle(client, line)

    def _handle(self, client: Client, line: bytes) -> None:
        parsed = protocol.parse_line(line)
        items = parsed if isinstance(parsed, list) else [parsed]
        answers = []
        for item in items:
            if isinstance(item, protocol.ErrorResponse):
                answers.append(item.to_bytes())
                continue
            self.requests += 1
            try:
                result = self.dispatch(client, item)
            except RpcError as exc:
                if not item.is_notification:
                    answers.append(protocol.error_response(item.id, exc))
                continue
            except Exception as exc:  # a bug: answered, never fatal to the cycle
                if not item.is_notification:
                    answers.append(protocol.error_response(
                        item.id, RpcError(protocol.INTERNAL_ERROR, f"internal error: {exc!r}")
                    ))  # fmt: skip
                continue
            if result is DEFERRED or item.is_notification:
                continue
            try:
                answers.append(protocol.response(item.id, result))
            except (TypeError, ValueError) as exc:
                answers.append(protocol.error_response(
                    item.id, RpcError(protocol.INTERNAL_ERROR, f"unencodable result: {exc}")
                ))  # fmt: skip
        if isinstance(parsed, list):
            client.send(protocol.batch_response(answers))
        else:
            for answer in answers:
                client.send(answer)

    def _flush(self, client: Client) -> None:
        if client.out:
            try:
                sent = client.sock.send(client.out)
                del client.out[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self.close_client(client)
                return
        if (client.closing and not client.out) or (
            client.closing and len(client.out) >= MAX_OUTPUT_BYTES
        ):
            self.close_client(client)

    def close_client(self, client: Client) -> None:
        if client in self.clients:
            self.clients.remove(client)
            with contextlib.suppress(KeyError, ValueError):
                self.selector.unregister(client.sock)
        with contextlib.suppress(OSError):
            client.sock.close()

    def close(self) -> None:
        for client in list(self.clients):
            self._flush(client)
            self.close_client(client)
        with contextlib.suppress(KeyError, ValueError):
            self.selector.unregister(self.listener)
        self.listener.close()
        self.selector.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)


def _is_socket(path: str) -> bool:
    import stat

    return stat.S_ISSOCK(os.stat(path).st_mode)
