"""The flight recorder: the telemetry ring's last seconds, written as CSV on a fault or on
request: formatted a little at a time in the cycle thread's spare time, written to disk
by a thread that does nothing else.

Formatting 10 s × 1 kHz rows takes over 100 ms of CPU, far longer than a period, and a
second Python thread doing it would hold the GIL against the cycle. So
:meth:`Recorder.start` only keeps the snapshot (the caller's cheap list copy of the ring)
and names the file, and :meth:`Recorder.step` formats rows until a deadline, in batches
sized from the measured cost per row. Every call that can block on the disk (creating
the file, writing each formatted batch, the fsyncs, the rename, removing a failed temp
file) runs in the I/O thread, which holds the GIL only between those calls: the batches
reach it through a bounded queue (:data:`MAX_IO_CHUNKS`); when the disk is slow, the
formatting waits for room (nothing is dropped; the snapshot is kept meanwhile). With
``sync_thread=False`` everything runs inline in a step instead (started only before its
deadline, but a blocking call is not bounded by it). A file appears atomically: it is
written as a hidden temp file in the same directory, fsynced, renamed with
:func:`os.replace`, and the directory fsynced.

A recording is a block of ``# key: value`` comment lines (``comment_lines`` says how many:
``numpy.genfromtxt(path, delimiter=",", names=True, skip_header=comment_lines)`` reads it),
the CSV header row, then one row per cycle, floats as :func:`repr` (exact; ``nan``,
``inf``, ``-inf`` for non-finite values, which ``float()`` reads back).
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import queue
import re
import threading
import time
import unicodedata
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Final

from dmcd import __version__
from dmcd.errors import ConfigError

Row = tuple[float, ...]

MAGIC: Final = "# dmcd flight recording"
"""The first line of every recording (anything else in the directory is not one)."""
FORMAT: Final = 1
MAX_PENDING: Final = 8
"""Recordings waiting behind the one being written; beyond that the oldest is dropped."""
MAX_ERRORS: Final = 16
"""Error messages kept for :meth:`Recorder.status` (the newest)."""
MAX_SLUG: Final = 48
MAX_BATCH_ROWS: Final = 32
"""Rows formatted between two looks at the clock, at most."""
MAX_ROW_NS: Final = 1_000_000
MAX_VALUE_CHARS: Final = 500
MAX_HEADER_LINES: Final = 200
MAX_HEADER_LINE_BYTES: Final = 4096
DIR_MODE: Final = 0o750
FILE_MODE: Final = 0o640

UNITS: Final[Mapping[str, str]] = {
    "t": "s", "x_ref": "m", "v_ref": "m/s", "a_ref": "m/s^2", "x": "m", "v": "m/s",
    "u": "N*m", "tau_a": "N*m", "tau_b": "N*m", "a": "m/s^2", "preload": "N*m", "zone": "1",
    "x_true": "m", "v_true": "m/s", "gap_a": "m", "gap_b": "m",
}  # fmt: skip
"""SI units of the runner's telemetry columns (the P, I, D terms are in the PID's own
units and are left out)."""

NAME: Final = re.compile(r"^(\d{8}T\d{6}\.\d{3}Z)-([a-z0-9-]{1,48})(?:\.(\d+))?\.csv$")
"""A recording's file name: UTC stamp, cause slug, and a counter from 2 when needed."""
TEMP: Final = re.compile(r"^\.(.+\.csv)\.(\d+)\.tmp$")
"""A recording being written: ``.NAME.PID.tmp``."""
_NOT_SLUG: Final = re.compile(r"[^a-z0-9]+")
_NOT_KEY: Final = re.compile(r"[^A-Za-z0-9_.-]+")
_CONTROL: Final = re.compile(r"[\x00-\x1f\x7f]")
_RESERVED: Final = frozenset(
    {"format", "comment_lines", "cause", "utc", "rows", "columns", "dmcd", "units"}
)

# Phases of a recording.
_OPEN, _WRITE, _SYNC, _WAIT, _PUBLISH = range(5)

_frepr: Final = float.__repr__


def slug(cause: str) -> str:
    """``cause`` for a file name: lowercase ASCII letters, digits and single hyphens, at
    most MAX_SLUG characters; ``recording`` if nothing is left."""
    text = unicodedata.normalize("NFKD", cause).encode("ascii", "ignore").decode("ascii")
    text = _NOT_SLUG.sub("-", text.lower()).strip("-")
    return text[:MAX_SLUG].rstrip("-") or "recording"


def utc_stamps(wall_ns: int) -> tuple[str, str]:
    """(``20261214T051503.123Z``, ``2026-12-14T05:15:03.123Z``) for a time.time_ns()."""
    seconds, rest = divmod(wall_ns, 1_000_000_000)
    tm = time.gmtime(seconds)
    ms = f".{rest // 1_000_000:03d}Z"
    return time.strftime("%Y%m%dT%H%M%S", tm) + ms, time.strftime("%Y-%m-%dT%H:%M:%S", tm) + ms


def _text(value: object) -> str:
    """A header value on one line: floats exact, control characters escaped, clipped."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = repr(value)
    elif value is None:
        text = "none"
    else:
        try:
            text = str(value)
        except Exception:  # a broken __str__ must not stop a fault recording
            text = f"<{type(value).__name__}>"
    if _CONTROL.search(text):
        text = _CONTROL.sub(lambda m: repr(m.group())[1:-1], text)
    text = text.strip()
    return text if len(text) <= MAX_VALUE_CHARS else text[: MAX_VALUE_CHARS - 3] + "..."


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = f" ({exc.filename})" if exc.filename else ""
        return f"{exc.strerror}{where}"
    return f"{type(exc).__name__}: {exc}"


def _cell(value: object) -> str:
    try:
        return _frepr(float(value))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return ""


def _create(dump: _Dump) -> None:
    """The hidden temp file, created exclusively, with the recording's header in it."""
    dump.doing = "creating"
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC
    dump.fd = os.open(dump.tmp, flags, FILE_MODE)
    dump.doing = "writing"
    _write_all(dump.fd, dump.header)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Dump:
    """One recording on its way to disk."""

    __slots__ = (
        "cause", "doing", "done", "error", "failure", "fd", "final", "header", "i",
        "name", "nbytes", "phase", "renamed", "rows", "tmp", "utc",
    )  # fmt: skip

    def __init__(self, name: str, final: Path, cause: str, utc: str, rows: Sequence[Row],
                 header: bytes) -> None:  # fmt: skip
        self.name = name
        self.final = final
        self.tmp = final.with_name(f".{name}.{os.getpid()}.tmp")
        self.cause = cause
        self.utc = utc
        self.rows = rows
        self.header = header
        self.phase = _OPEN
        self.i = 0  # next row to write
        self.fd = -1
        self.nbytes = 0
        self.doing = "creating"
        self.done = False  # set by the sync thread
        self.error: BaseException | None = None  # set by the I/O thread
        self.failure: BaseException | None = None  # the cycle thread's, awaiting the abort
        self.renamed = False


MAX_IO_CHUNKS: Final = 8
"""Hand-overs of formatted rows waiting for the I/O thread, at most (≤ 8 × ~256 KiB)."""
HAND_OVER_BYTES: Final = 256 * 1024
"""Formatted rows are handed to the I/O thread in chunks of about this size (or the
recording's end): each hand-over wakes it, and its taking the GIL interrupts the cycle
thread, so a few per recording, not one per step."""

_CREATE, _APPEND, _CLOSE, _ABORT = range(4)  # the I/O thread's jobs


class _IoThread:
    """A thread for the calls that block on the disk: create, write, fsync, close,
    rename, unlink. They release the GIL. Jobs run in order; after a failure the rest of
    that recording's jobs are skipped, its temp file removed, and the error handed back
    (``dump.error``, then ``dump.done``)."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[tuple[int, _Dump, bytes] | None] = queue.SimpleQueue()
        self.submitted = 0  # written by the cycle thread only
        self.completed = 0  # written by the I/O thread only
        self._thread = threading.Thread(target=self._run, name="dmcd-recorder-io", daemon=True)
        self._thread.start()

    @property
    def outstanding(self) -> int:
        return self.submitted - self.completed

    def submit(self, job: int, dump: _Dump, data: bytes = b"") -> None:
        self.submitted += 1
        self._jobs.put((job, dump, data))

    def close(self, timeout_s: float) -> None:
        self._jobs.put(None)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            job, dump, data = item
            try:
                if not dump.done:
                    self._do(job, dump, data)
            except BaseException as exc:  # handed back to the cycle thread, never lost
                _discard(dump)
                dump.error = exc
                dump.done = True
            self.completed += 1

    @staticmethod
    def _do(job: int, dump: _Dump, data: bytes) -> None:
        if job == _CREATE:
            _create(dump)
        elif job == _APPEND:
            _write_all(dump.fd, data)
        elif job == _CLOSE:
            _publish(dump)
            dump.done = True
        else:  # _ABORT: the cycle thread gave up on it (a formatting error, close)
            _discard(dump)
            dump.done = True


def _discard(dump: _Dump) -> None:
    """Close and remove a recording's temp file (never raises)."""
    if dump.fd >= 0:
        fd, dump.fd = dump.fd, -1
        with contextlib.suppress(OSError):
            os.close(fd)
    if not dump.renamed:
        with contextlib.suppress(OSError):
            os.unlink(dump.tmp)


def _publish(dump: _Dump) -> None:
    """fsync, close, rename into place, fsync the directory (blocking)."""
    dump.doing = "syncing"
    os.fsync(dump.fd)
    fd, dump.fd = dump.fd, -1
    os.close(fd)
    dump.doing = "renaming"
    os.replace(dump.tmp, dump.final)
    dump.renamed = True
    dump.doing = "syncing the directory"
    _fsync_dir(dump.final.parent)


class Recorder:
    """Writes telemetry snapshots to ``state_dir`` as CSV, incrementally, one at a time.

    ``columns`` names the values of each row. ``clock_ns`` is the clock that deadlines
    refer to, ``wall_ns`` names the files (UTC); both injectable for tests. Nothing here
    raises into the cycle: a failed recording is counted and its error kept.
    """

    def __init__(
        self,
        state_dir: str | os.PathLike[str],
        columns: Sequence[str],
        *,
        max_pending: int = MAX_PENDING,
        sync_thread: bool = True,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if max_pending < 0:
            raise ValueError(f"max_pending must be ≥ 0, got {max_pending}")
        self.state_dir = Path(state_dir)
        self.columns = tuple(columns)
        self.max_pending = max_pending
        self._clock_ns = clock_ns
        self._wall_ns = wall_ns
        self._units = " ".join(f"{c}={UNITS[c]}" for c in self.columns if c in UNITS)
        self._csv_header = ",".join(self.columns) + "\n"
        self._queue: deque[_Dump] = deque()
        self._active: _Dump | None = None
        self._reserved: set[str] = set()
        self._row_ns = 0  # cost of a row (format + write), ns; 0: not measured yet
        self._max_batch = 1  # doubles per batch up to MAX_BATCH_ROWS: estimates start rough
        self.errors: deque[str] = deque(maxlen=MAX_ERRORS)
        self.written = 0
        self.failed = 0
        self.dropped = 0
        self.stale_removed = remove_stale_temps(self.state_dir)
        self._index = list_recordings(self.state_dir)
        self._io = _IoThread() if sync_thread else None
        self._out: list[bytes] = []  # formatted rows not yet handed to the I/O thread
        self._out_bytes = 0

    # -- the cycle thread's calls ---------------------------------------------------------

    @property
    def busy(self) -> bool:
        """Whether a recording is being written or waiting."""
        return self._active is not None

    @property
    def pending(self) -> int:
        """Recordings not yet on disk: the one being written and those waiting."""
        return len(self._queue) + (self._active is not None)

    def start(self, cause: str, rows: Sequence[Row], meta: Mapping[str, object]) -> Path:
        """Queue ``rows`` (a snapshot the recorder keeps; not copied) as a recording of
        ``cause``, with ``meta`` (e.g. the cycle number and the values at the fault) in its
        header; returns the path it will have. Cheap: no I/O beyond a name check."""
        compact, iso = utc_stamps(self._wall_ns())
        name = self._unique(f"{compact}-{slug(cause)}")
        dump = _Dump(name, self.state_dir / name, cause, iso, rows,
                     self._header(cause, iso, len(rows), meta))  # fmt: skip
        self._reserved.add(name)
        if self._active is None:
            self._active = dump
        elif len(self._queue) < self.max_pending:
            self._queue.append(dump)
        else:  # the oldest waiting one makes room (or this one, if none may wait)
            old = self._queue.popleft() if self._queue else dump
            if old is not dump:
                self._queue.append(dump)
            self._reserved.discard(old.name)
            self.dropped += 1
            self.errors.append(f"{old.name}: dropped: more than {self.max_pending} waiting")
        return dump.final

    def step(self, deadline_ns: int) -> bool:
        """Write until ``clock_ns()`` reaches ``deadline_ns``; True while work remains.

        The clock is read after every batch, and a batch is sized to end before the
        deadline from the measured cost per row, so the overrun is about a row's cost
        (plus a blocking sync with ``sync_thread=False``)."""
        if self._active is None:
            return False
        while self._active is not None:
            try:
                self._work(deadline_ns)
                break
            except Exception as exc:  # never into the cycle: the recording fails, not the loop
                dump = self._active
                if self._io is None or dump.phase == _OPEN:
                    self._fail(dump, exc)  # then the next one, if there is time
                else:  # its file is the I/O thread's: removed there, then counted here
                    dump.failure = exc
                    dump.phase = _WAIT
                    self._io.submit(_ABORT, dump)
        return self._active is not None

    # -- reading back ---------------------------------------------------------------------

    def recordings(self, limit: int | None = None) -> list[dict[str, Any]]:
        """The recordings in ``state_dir``, newest first (see :func:`list_recordings`):
        those found at start-up plus those written since; no disk access."""
        index = self._index if limit is None else self._index[:limit]
        return [dict(entry) for entry in index]

    def rescan(self) -> None:
        """Re-read the directory (files deleted or added by others); reads every header,
        so not in the cycle."""
        self._index = list_recordings(self.state_dir)

    def status(self) -> dict[str, Any]:
        """What the recorder is doing and what went wrong (the newest errors);
        ``rows_written`` counts the active recording's rows formatted so far (with the I/O
        thread, some may still be on their way to the disk)."""
        active = self._active
        return {
            "state_dir": str(self.state_dir),
            "active": None if active is None else active.name,
            "rows_written": None if active is None else active.i,
            "pending": self.pending,
            "written": self.written,
            "failed": self.failed,
            "dropped": self.dropped,
            "errors": list(self.errors),
        }

    def faults(self, limit: int | None = None) -> dict[str, Any]:
        """The result of the daemon's ``faults`` method."""
        return {
            "state_dir": str(self.state_dir),
            "recordings": self.recordings(limit),
            "pending": self.pending,
            "errors": list(self.errors),
        }

    # -- outside the cycle ----------------------------------------------------------------

    def drain(self, timeout_s: float, budget_ns: int = 5_000_000) -> bool:
        """Finish every recording, in steps of ``budget_ns``, for at most ``timeout_s``
        (at shutdown); True if nothing is left."""
        end = time.monotonic_ns() + int(timeout_s * 1e9)
        while self.busy:
            now = time.monotonic_ns()
            if now >= end:
                return False
            self.step(min(now + budget_ns, end))
            active, io = self._active, self._io
            if (
                active is not None
                and io is not None
                and ((active.phase == _WAIT and not active.done) or io.outstanding >= MAX_IO_CHUNKS)
            ):
                time.sleep(0.0002)  # the I/O thread is on it
        return True

    def close(self) -> None:
        """Abandon what is not written (temp files removed) and stop the I/O thread."""
        for dump in self._queue:
            self._reserved.discard(dump.name)
        self._queue.clear()
        active = self._active
        if active is not None and self._io is not None and active.phase != _WAIT:
            active.failure = RuntimeError("abandoned: the recorder closed")
            active.phase = _WAIT
            self._io.submit(_ABORT, active)  # after the jobs already queued for it
        if active is not None and active.phase == _WAIT:
            end = time.monotonic() + 5.0
            while not active.done and time.monotonic() < end:
                time.sleep(0.001)
        if self._io is not None:
            self._io.close(5.0)
            self._io = None
        if active is None:
            return
        failure = active.error or active.failure
        if active.phase == _WAIT and active.done and failure is None:
            self._finish(active)
        elif active.phase != _WAIT or active.done:
            self._fail(active, failure or RuntimeError("abandoned: the recorder closed"))
        else:  # the I/O thread is stuck in the kernel: leave it the file descriptor
            self._active = None
            self.failed += 1
            self.errors.append(f"{active.name}: {active.doing} did not end within 5 s")

    # -- inside -----------------------------------------------------------------------------

    def _unique(self, base: str) -> str:
        name, n = f"{base}.csv", 1
        while name in self._reserved or os.path.lexists(self.state_dir / name):
            n += 1
            name = f"{base}.{n}.csv"
        return name

    def _header(self, cause: str, utc: str, rows: int, meta: Mapping[str, object]) -> bytes:
        lines = [
            f"cause: {_text(cause)}",
            f"utc: {utc}",
            f"rows: {rows}",
            f"columns: {len(self.columns)}",
            f"dmcd: {__version__}",
        ]
        if self._units:
            lines.append(f"units: {self._units}")
        for key, value in meta.items():
            name = _NOT_KEY.sub("_", str(key)) or "_"
            lines.append(f"{'meta.' if name in _RESERVED else ''}{name}: {_text(value)}")
        count = len(lines) + 3  # with the magic, format and comment_lines lines
        head = [MAGIC, f"# format: {FORMAT}", f"# comment_lines: {count}"]
        text = "\n".join(head + [f"# {line}" for line in lines]) + "\n" + self._csv_header
        return text.encode("utf-8", "backslashreplace")

    def _work(self, deadline_ns: int) -> None:
        try:
            self._steps(deadline_ns)
        except BaseException:
            self._out.clear()  # the recording fails: its rows are not written
            self._out_bytes = 0
            raise

    def _hand_over(self, dump: _Dump) -> None:
        """The formatted rows so far to the I/O thread, in one job."""
        io = self._io
        if self._out and io is not None:
            io.submit(_APPEND, dump, b"".join(self._out))
        self._out.clear()
        self._out_bytes = 0

    def _steps(self, deadline_ns: int) -> None:
        clock = self._clock_ns
        now = clock()
        first = True  # the step's first batch
        while now < deadline_ns:
            dump = self._active
            if dump is None:
                return
            io = self._io
            if io is not None and dump.done and dump.phase != _WAIT:
                dump.phase = _WAIT  # the I/O thread failed it: its error is taken below
            phase = dump.phase
            if phase == _WRITE:
                if not self._write_batch(dump, now, deadline_ns, first):
                    return
                first = False
            elif phase == _OPEN and io is not None:
                io.submit(_CREATE, dump)
                dump.nbytes = len(dump.header)
                dump.phase = _WRITE
            elif phase == _OPEN:
                _create(dump)
                dump.nbytes = len(dump.header)
                dump.phase = _WRITE
            elif phase == _SYNC:
                if io is not None:
                    self._hand_over(dump)
                    dump.phase = _WAIT
                    io.submit(_CLOSE, dump)
                    return
                dump.doing = "syncing"
                os.fsync(dump.fd)
                fd, dump.fd = dump.fd, -1
                os.close(fd)
                dump.phase = _PUBLISH
            elif phase == _PUBLISH:
                dump.doing = "renaming"
                os.replace(dump.tmp, dump.final)
                dump.renamed = True
                dump.doing = "syncing the directory"
                _fsync_dir(self.state_dir)
                self._finish(dump)
            else:  # _WAIT: the I/O thread has it
                if not dump.done:
                    return
                failure = dump.error or dump.failure
                if failure is not None:
                    self._fail(dump, failure)
                else:
                    self._finish(dump)
            now = clock()

    def _write_batch(self, dump: _Dump, now: int, deadline_ns: int, first: bool) -> bool:
        """Format and write rows for half the time left at the measured cost per row (a
        last row if one fits), so batches shrink toward the deadline and a costlier batch
        overshoots by little; the first batches are 1, 2, 4, ... rows while the cost is
        learnt, then at most MAX_BATCH_ROWS. False when no row fits, or the I/O thread's
        queue is full (the disk is slow: the formatting waits, nothing is dropped)."""
        io = self._io
        if io is not None and io.outstanding >= MAX_IO_CHUNKS:
            return False
        est = self._row_ns
        left = deadline_ns - now
        fit = (left // (2 * est) or left // est) if est else 1
        if fit < 1:
            if first:  # not one row in a whole step: let a pessimistic estimate recover
                self._row_ns = est - (est >> 3)
            return False
        rows, i = dump.rows, dump.i
        j = min(i + fit, i + self._max_batch, len(rows))
        if self._max_batch < MAX_BATCH_ROWS:
            self._max_batch *= 2
        if j > i:
            batch = rows[i:j]
            try:
                text = "\n".join([",".join(map(_frepr, row)) for row in batch]) + "\n"
            except TypeError:  # not all plain floats: the slow way, never an exception
                text = "\n".join([",".join(map(_cell, row)) for row in batch]) + "\n"
            data = text.encode("ascii", "backslashreplace")
            if io is not None:
                self._out.append(data)
                self._out_bytes += len(data)
                if self._out_bytes >= HAND_OVER_BYTES:
                    self._hand_over(dump)
            else:
                _write_all(dump.fd, data)
            dump.nbytes += len(data)
            dump.i = j
            per = min(max((self._clock_ns() - now) // (j - i), 1), MAX_ROW_NS)
            # up at once, down by a quarter of the difference: one fast batch is no proof
            self._row_ns = per if per > est else est - ((est - per) >> 2)
        if j >= len(rows):
            dump.phase = _SYNC
        return True

    def _next(self) -> None:
        self._active = self._queue.popleft() if self._queue else None

    def _finish(self, dump: _Dump) -> None:
        if self._active is dump:
            self._next()
        self._reserved.discard(dump.name)
        self.written += 1
        entry = {"file": dump.name, "utc": dump.utc, "cause": _text(dump.cause),
                 "rows": len(dump.rows), "bytes": dump.nbytes}  # fmt: skip
        self._index.insert(0, entry)

    def _fail(self, dump: _Dump, exc: BaseException) -> None:
        if self._active is dump:
            self._next()
        self._reserved.discard(dump.name)
        if self._io is None:  # inline; else the I/O thread has removed it already
            _discard(dump)
        self.failed += 1
        self.errors.append(f"{dump.name}: {dump.doing} failed: {_reason(exc)}")


# -- the directory ----------------------------------------------------------------------------


def read_header(path: str | os.PathLike[str]) -> dict[str, str] | None:
    """The ``# key: value`` lines of a recording, or None if it is not one (or unreadable).
    Reads only the comment lines."""
    out: dict[str, str] = {}
    try:
        with open(path, "rb") as f:
            if f.readline(MAX_HEADER_LINE_BYTES).rstrip(b"\r\n") != MAGIC.encode():
                return None
            for _ in range(MAX_HEADER_LINES):
                line = f.readline(MAX_HEADER_LINE_BYTES)
                if not line.startswith(b"#"):
                    break
                key, sep, value = line[1:].decode("utf-8", "replace").strip().partition(": ")
                if sep and key not in out:
                    out[key] = value
    except OSError:
        return None
    return out


def list_recordings(state_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every recording in ``state_dir``, newest first: ``file`` (name), ``utc``, ``cause``,
    ``rows``, ``bytes``. Temp files and foreign files are ignored; a missing directory
    has none. Reads each file's header lines only."""
    found: list[tuple[tuple[str, int], dict[str, Any]]] = []
    try:
        entries = list(os.scandir(state_dir))
    except OSError:
        return []
    for entry in entries:
        match = NAME.match(entry.name)
        if match is None:
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            size = entry.stat(follow_symlinks=False).st_size
        except OSError:
            continue
        header = read_header(entry.path)
        if header is None:
            continue
        try:
            rows = int(header.get("rows", ""))
        except ValueError:
            rows = -1
        stamp, _, seq = match.groups()
        utc = header.get("utc") or stamp
        entry_info = {"file": entry.name, "utc": utc, "cause": header.get("cause", ""),
                      "rows": rows, "bytes": size}  # fmt: skip
        found.append(((stamp, int(seq or 1)), entry_info))
    found.sort(key=lambda item: item[0], reverse=True)
    return [info for _, info in found]


def read_recording(
    path: str | os.PathLike[str],
) -> tuple[dict[str, str], tuple[str, ...], list[Row]]:
    """(header, columns, rows) of a recording, rows as floats (empty cells as NaN)."""
    header = read_header(path)
    if header is None:
        raise ConfigError(f"{os.fspath(path)!r} is not a dmcd flight recording")
    with open(path, newline="", encoding="utf-8") as f:
        lines = (line for line in f if not line.startswith("#"))
        reader = csv.reader(lines)
        columns = tuple(next(reader, []))
        rows = [tuple(float(c) if c else math.nan for c in cells) for cells in reader if cells]
    return header, columns, rows


def remove_stale_temps(state_dir: str | os.PathLike[str]) -> int:
    """Remove temp files left by recorders whose process is gone (a crash mid-write);
    returns how many."""
    removed = 0
    try:
        entries = list(os.scandir(state_dir))
    except OSError:
        return 0
    for entry in entries:
        match = TEMP.match(entry.name)
        if match is None or int(match.group(2)) == os.getpid():
            continue
        try:
            os.kill(int(match.group(2)), 0)
            continue  # that process still runs (another dmcd using this directory)
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue
        with contextlib.suppress(OSError):
            os.unlink(entry.path)
            removed += 1
    return removed


def resolve_state_dir(
    configured: str, environ: Mapping[str, str] | None = None, create: bool = True
) -> Path:
    """Where recordings go: ``configured`` (``daemon.state_dir``) if not empty, else
    ``$STATE_DIRECTORY`` (systemd's ``StateDirectory=``; the first of a colon-separated
    list), else ``$XDG_STATE_HOME/dmcd``, else ``~/.local/state/dmcd``. Created (mode
    0750) unless it exists; ConfigError naming the path if that fails or it is not a
    writable directory."""
    env = os.environ if environ is None else environ
    systemd = env.get("STATE_DIRECTORY", "").split(":")[0]
    xdg = env.get("XDG_STATE_HOME", "")
    if configured:
        path, source = Path(configured).expanduser(), "daemon.state_dir"
    elif systemd:
        path, source = Path(systemd), "$STATE_DIRECTORY"
    elif os.path.isabs(xdg):  # the XDG spec: a relative value is to be ignored
        path, source = Path(xdg) / "dmcd", "$XDG_STATE_HOME"
    else:
        home = env.get("HOME") or os.path.expanduser("~")
        path, source = Path(home) / ".local" / "state" / "dmcd", "the default"
    if create:
        where = f"flight recorder directory {str(path)!r} (from {source})"
        try:
            path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
        except FileExistsError:
            raise ConfigError(f"{where} exists and is not a directory") from None
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise ConfigError(f"cannot create the {where}: {reason}") from None
        if not path.is_dir():
            raise ConfigError(f"{where} is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise ConfigError(f"{where} is not writable")
    return path
