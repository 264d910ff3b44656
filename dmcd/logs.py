"""Logging through structlog: readable on a terminal, one JSON object per line otherwise.

A log call never blocks on its stream: it stamps the event and appends it to a bounded
queue (a ``deque`` append, no lock held); a writer thread renders it (a traceback is
formatted there, not in the caller) and writes it to stderr. A stderr that nobody reads
(a full pipe, journald's back-pressure) then stalls only the writer; once the queue is
full, further lines are dropped and counted (:func:`counters`, the daemon's ``status``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, MutableMapping
from typing import Any, TextIO

import structlog

QUEUE_LINES = 1024
"""Lines waiting for the writer at most; beyond that a line is dropped and counted."""

Render = Callable[[MutableMapping[str, Any]], str]


class LogWriter:
    """Renders and writes queued log events from a thread of its own (daemon thread).

    ``put`` is what a caller pays: a length check and a ``deque.append`` (atomic under the
    GIL), plus an ``Event.set`` when the writer may be asleep."""

    def __init__(self, stream: TextIO, render: Render, max_lines: int = QUEUE_LINES) -> None:
        self.stream = stream
        self.render = render
        self.max_lines = max_lines
        self.queued: deque[MutableMapping[str, Any] | logging.LogRecord] = deque()
        self.dropped = 0
        self.written = 0
        self.errors = 0  # lines the stream refused (closed, EPIPE): lost, counted
        self._busy = False  # the writer holds a line it has not written yet
        self._wake = threading.Event()
        self._std = logging.Formatter("%(levelname)s:%(name)s:%(message)s")
        try:
            self._fd: int | None = stream.fileno()
        except (AttributeError, OSError, ValueError):  # e.g. a StringIO, pytest's capture
            self._fd = None
        self._thread = threading.Thread(target=self._run, name="dmcd-log-writer", daemon=True)
        self._thread.start()

    def put(self, item: MutableMapping[str, Any] | logging.LogRecord) -> None:
        if len(self.queued) >= self.max_lines:
            self.dropped += 1
            return
        self.queued.append(item)
        if not self._wake.is_set():
            self._wake.set()

    def counters(self) -> dict[str, int]:
        return {"queued": len(self.queued), "written": self.written, "dropped": self.dropped,
                "errors": self.errors}  # fmt: skip

    def flush(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the queue to be written; True if it was."""
        end = time.monotonic() + timeout_s
        while self.queued or self._busy:
            if time.monotonic() >= end:
                return False
            self._wake.set()
            time.sleep(0.001)
        return True

    def _run(self) -> None:
        queued = self.queued
        while True:
            self._wake.wait()
            self._wake.clear()
            while queued:
                self._busy = True
                item = queued.popleft()
                try:
                    self._write(self._line(item) + "\n")
                    self.written += 1
                except Exception:  # a closed stream or a bad value: the line is lost
                    self.errors += 1
                self._busy = False

    def _line(self, item: MutableMapping[str, Any] | logging.LogRecord) -> str:
        if isinstance(item, logging.LogRecord):
            return self._std.format(item)
        return self.render(item)

    def _write(self, text: str) -> None:
        if self._fd is None:
            self.stream.write(text)
            self.stream.flush()
            return
        # os.write on the descriptor: it blocks with the GIL released, and holds no
        # lock of the stream's that another thread writing to stderr would wait for
        view = memoryview(text.encode("utf-8", "backslashreplace"))
        while view:
            view = view[os.write(self._fd, view) :]


class _Handler(logging.Handler):
    """The stdlib loggers (python-can, canopen) into the same queue."""

    def __init__(self, writer: LogWriter) -> None:
        super().__init__()
        self.writer = writer

    def emit(self, record: logging.LogRecord) -> None:
        self.writer.put(record)

    def handle(self, record: logging.LogRecord) -> bool:  # no handler lock: put never blocks
        if self.filter(record):
            self.emit(record)
        return True


class _QueuedLogger:
    """structlog's logger: hands the stamped event on (rendered by the writer)."""

    def __init__(self, writer: LogWriter) -> None:
        self.writer = writer

    def msg(self, event: MutableMapping[str, Any]) -> None:
        self.writer.put(event)

    log = debug = info = warn = warning = msg
    fatal = failure = err = error = critical = exception = msg


_writer: LogWriter | None = None


def _pass_dict(logger: Any, name: str, event: MutableMapping[str, Any]) -> Any:
    """The last processor in the caller: the event dict itself goes to the writer. An
    ``exc_info=True`` (``log.exception``) is resolved here, where the exception is
    active: in the writer thread ``sys.exc_info()`` would find none."""
    if event.get("exc_info") is True:
        event["exc_info"] = sys.exc_info()[1] or False
    return (event,), {}


def configure(level: int = logging.INFO, stream: TextIO | None = None,
              max_lines: int = QUEUE_LINES) -> LogWriter:  # fmt: skip
    """Set up structlog (and the stdlib loggers of python-can and canopen) for a process:
    events stamped in the caller, rendered and written by one writer thread."""
    global _writer
    out = sys.stderr if stream is None else stream
    renderer: structlog.types.Processor = (
        structlog.dev.ConsoleRenderer() if out.isatty() else structlog.processors.JSONRenderer()
    )
    render_chain: list[structlog.types.Processor] = [
        structlog.processors.format_exc_info,
        renderer,
    ]
    if isinstance(renderer, structlog.dev.ConsoleRenderer):
        render_chain = [renderer]  # it formats the exception itself

    def render(event: MutableMapping[str, Any]) -> str:
        value: Any = event
        for proc in render_chain:
            value = proc(None, "", value)
        return str(value)

    if _writer is not None:
        _writer.flush(1.0)
    writer = LogWriter(out, render, max_lines)
    _writer = writer
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            _pass_dict,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=lambda *args: _QueuedLogger(writer),
        cache_logger_on_first_use=True,
    )
    root = logging.getLogger()
    for handler in list(root.handlers):
        if isinstance(handler, _Handler):
            root.removeHandler(handler)
    root.addHandler(_Handler(writer))
    root.setLevel(logging.WARNING)
    return writer


def set_queue_lines(max_lines: int) -> None:
    """Bound the queue at ``max_lines`` from now on (``daemon.log_queue_lines``)."""
    if _writer is not None:
        _writer.max_lines = max_lines


def counters() -> dict[str, int]:
    """The log queue's counters: queued, written, dropped (queue full), errors."""
    if _writer is None:
        return {"queued": 0, "written": 0, "dropped": 0, "errors": 0}
    return _writer.counters()


def flush(timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for every queued line to be written (at exit)."""
    if _writer is None:
        return True
    with contextlib.suppress(Exception):
        return _writer.flush(timeout_s)
    return False
