"""The flight recorder: atomic files, exact content, names, the queue, failures, deadlines.

Deadlines are tested on a simulated clock that advances with the rows written, so the
tests never depend on this machine's speed. ``python -m tests.test_recorder`` measures a
real 10 s × 1 kHz dump spread over 0.5 ms steps (a benchmark, not a test).
"""

from __future__ import annotations

import argparse
import calendar
import errno
import itertools
import math
import os
import random
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dmcd
from dmcd.errors import ConfigError
from dmcd.runtime import recorder as rec_mod
from dmcd.runtime.recorder import (
    MAGIC,
    MAX_BATCH_ROWS,
    Recorder,
    list_recordings,
    read_header,
    read_recording,
    resolve_state_dir,
    slug,
)
from dmcd.runtime.runner import COLUMNS

WALL_NS = (calendar.timegm((2026, 12, 14, 5, 15, 3)) * 1000 + 123) * 1_000_000
"""2026-12-14T05:15:03.123Z."""
STAMP = "20261214T051503.123Z"


def fixed_wall() -> int:
    return WALL_NS


def make_rows(n: int, seed: int = 1, columns: int = len(COLUMNS)) -> list[tuple[float, ...]]:
    """Full-precision floats over many magnitudes, with the awkward ones mixed in."""
    rng = random.Random(seed)
    special = [math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, 1.7976931348623157e308, 0.1]
    rows = []
    for i in range(n):
        row = [rng.gauss(0.0, 1.0) * 10.0 ** rng.randint(-9, 6) for _ in range(columns)]
        row[0] = i * 1e-3
        if i % 7 == 3:
            row[1 + i % (columns - 1)] = special[i % len(special)]
        rows.append(tuple(row))
    return rows


def same(a: Sequence[tuple[float, ...]], b: Sequence[tuple[float, ...]]) -> bool:
    """Equal float for float, NaN included, -0.0 distinct from 0.0 (repr-exact)."""
    return [tuple(map(repr, r)) for r in a] == [tuple(map(repr, r)) for r in b]


def drain(rec: Recorder) -> None:
    assert rec.drain(10.0), rec.status()


def files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


@pytest.fixture(params=[False, True], ids=["inline-sync", "sync-thread"])
def sync_thread(request: pytest.FixtureRequest) -> bool:
    return bool(request.param)


@pytest.fixture
def recorder(tmp_path: Path, sync_thread: bool) -> Iterator[Recorder]:
    rec = Recorder(tmp_path, COLUMNS, sync_thread=sync_thread, wall_ns=fixed_wall)
    yield rec
    rec.close()


# -- names ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cause", "expected"),
    [
        ("feedback missing in 3 cycles in a row", "feedback-missing-in-3-cycles-in-a-row"),
        ("Feedback MISSING", "feedback-missing"),
        ("drive a: EMCY 0x8611 (following error)", "drive-a-emcy-0x8611-following-error"),
        ("Überstrom — Motor b", "uberstrom-motor-b"),
        ("  --weird//../..\\name--  ", "weird-name"),
        ("", "recording"),
        ("!!!", "recording"),
        ("x" * 60, "x" * 48),
        ("a" * 47 + " b", "a" * 47),  # no trailing hyphen after the cut
    ],
)
def test_slug(cause: str, expected: str) -> None:
    assert slug(cause) == expected
    assert len(slug(cause)) <= 48


def test_file_name_is_utc_time_and_cause(recorder: Recorder, tmp_path: Path) -> None:
    path = recorder.start("feedback missing", make_rows(3), {})
    assert path == tmp_path / f"{STAMP}-feedback-missing.csv"
    drain(recorder)
    assert files(tmp_path) == [path.name]
    assert read_header(path)["utc"] == "2026-12-14T05:15:03.123Z"  # type: ignore[index]


def test_names_are_unique_under_many_dumps_in_the_same_millisecond(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, ["t"], max_pending=64, sync_thread=False, wall_ns=fixed_wall)
    paths = [rec.start("fault", [(float(i),)], {}) for i in range(30)]
    paths.append(rec.start("other", [(1.0,)], {}))
    names = [p.name for p in paths]
    assert len(set(names)) == len(names)
    assert names[:3] == [f"{STAMP}-fault.csv", f"{STAMP}-fault.2.csv", f"{STAMP}-fault.3.csv"]
    assert names[-1] == f"{STAMP}-other.csv"
    drain(rec)
    assert files(tmp_path) == sorted(names)
    # A new recorder (a restarted daemon) in the same millisecond: the files on disk count.
    again = Recorder(tmp_path, ["t"], sync_thread=False, wall_ns=fixed_wall)
    assert again.start("fault", [(0.0,)], {}).name == f"{STAMP}-fault.31.csv"
    for i, path in enumerate(paths[:30]):  # each file holds what its start() was given
        assert read_recording(path)[2] == [(float(i),)]


# -- content --------------------------------------------------------------------------------


def test_rows_read_back_exactly(recorder: Recorder) -> None:
    rows = make_rows(2000)
    path = recorder.start("round trip", rows, {"cycle": 123})
    drain(recorder)
    header, columns, back = read_recording(path)
    assert columns == COLUMNS
    assert same(back, rows)
    assert header["rows"] == "2000" and header["columns"] == str(len(COLUMNS))


def test_csv_and_numpy_read_it(recorder: Recorder) -> None:
    rows = make_rows(500)
    path = recorder.start("numpy", rows, {})
    drain(recorder)
    header = read_header(path)
    assert header is not None
    skip = int(header["comment_lines"])
    lines = path.read_text().splitlines()
    assert all(line.startswith("#") for line in lines[:skip])
    assert lines[skip] == ",".join(COLUMNS)
    table = np.genfromtxt(path, delimiter=",", names=True, skip_header=skip)
    assert table.dtype.names == COLUMNS
    for name in COLUMNS:
        j = COLUMNS.index(name)
        np.testing.assert_array_equal(table[name], np.array([r[j] for r in rows]))
    plain = np.loadtxt(path, delimiter=",", comments="#", skiprows=skip + 1)
    np.testing.assert_array_equal(plain, np.array(rows))


def test_header_block(recorder: Recorder, tmp_path: Path) -> None:
    meta: dict[str, object] = {
        "cycle": 987654,
        "t": 987.654,
        "fault": "feedback missing\nin 3 cycles",
        "x": math.nan,
        "enabled": True,
        "none": None,
        "cause": "shadowed",
        "wéird key!": 1,
    }
    path = recorder.start("feedback missing", make_rows(10), meta)
    drain(recorder)
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[0] == MAGIC
    header = read_header(path)
    assert header is not None
    assert int(header["comment_lines"]) == sum(1 for line in lines if line.startswith("#"))
    assert header["format"] == "1"
    assert header["cause"] == "feedback missing"
    assert header["utc"] == "2026-12-14T05:15:03.123Z"
    assert header["rows"] == "10"
    assert header["dmcd"] == dmcd.__version__
    assert "x_ref=m" in header["units"] and "tau_a=N*m" in header["units"]
    assert "p_term" not in header["units"]
    assert header["cycle"] == "987654"
    assert header["t"] == "987.654"
    assert header["fault"] == "feedback missing\\nin 3 cycles"  # one line, escaped
    assert header["x"] == "nan"
    assert header["enabled"] == "true" and header["none"] == "none"
    assert header["meta.cause"] == "shadowed"
    assert header["w_ird_key_"] == "1"


def test_rows_that_are_not_plain_floats_do_not_stop_the_recording(recorder: Recorder) -> None:
    rows: list[Any] = [(1.0, 2.0), (3, None), ("4.5", "abc"), (), (np.float64(0.25), True)]
    path = recorder.start("odd rows", rows, {})
    drain(recorder)
    assert recorder.status()["failed"] == 0
    body = path.read_text().splitlines()[int(read_header(path)["comment_lines"]) + 1 :]  # type: ignore[index]
    assert body == ["1.0,2.0", "3.0,", "4.5,", "", "0.25,1.0"]


# -- the directory --------------------------------------------------------------------------


def test_list_recordings(tmp_path: Path) -> None:
    walls = iter([WALL_NS, WALL_NS + 1_000_000, WALL_NS + 2_000_000, WALL_NS + 2_000_000])
    rec = Recorder(tmp_path, COLUMNS, sync_thread=False, wall_ns=lambda: next(walls))
    sizes = {}
    for cause, n in (("first", 5), ("second", 7), ("third one", 0), ("third one", 1)):
        path = rec.start(cause, make_rows(n), {"cycle": n})
        drain(rec)
        sizes[path.name] = path.stat().st_size
    # Foreign files, a half-written one, a directory and one with a broken header.
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / f".{STAMP}-x.csv.123.tmp").write_text(MAGIC + "\n")
    (tmp_path / f"{STAMP}-foreign.csv").write_text("t,x\n1,2\n")
    (tmp_path / f"{STAMP}-dir.csv").mkdir()
    listing = list_recordings(tmp_path)
    assert [e["file"] for e in listing] == [
        "20261214T051503.125Z-third-one.2.csv",
        "20261214T051503.125Z-third-one.csv",
        "20261214T051503.124Z-second.csv",
        f"{STAMP}-first.csv",
    ]
    assert listing[2] == {
        "file": "20261214T051503.124Z-second.csv",
        "utc": "2026-12-14T05:15:03.124Z",
        "cause": "second",
        "rows": 7,
        "bytes": sizes["20261214T051503.124Z-second.csv"],
    }
    assert [e["rows"] for e in listing] == [1, 0, 7, 5]
    # The recorder's own index (no disk access) says the same about its files.
    assert rec.recordings() == listing
    assert rec.recordings(limit=1) == listing[:1]
    assert Recorder(tmp_path, COLUMNS, sync_thread=False).recordings() == listing
    assert list_recordings(tmp_path / "missing") == []


def test_faults_result(recorder: Recorder, tmp_path: Path) -> None:
    recorder.start("one", make_rows(3), {})
    drain(recorder)
    recorder.start("two", make_rows(3), {})
    result = recorder.faults()
    assert set(result) == {"state_dir", "recordings", "pending", "errors"}
    assert result["state_dir"] == str(tmp_path)
    assert result["pending"] == 1
    assert [r["cause"] for r in result["recordings"]] == ["one"]
    assert result["errors"] == []


# -- atomicity ------------------------------------------------------------------------------


class RowClock:
    """Simulated time: ``base`` plus the cost of every row written so far."""

    def __init__(self, cost_ns: Callable[[int], int] | int, rows_per_dump: int) -> None:
        self.base = 0
        self.rows_per_dump = rows_per_dump
        self.rec: Recorder | None = None
        self.cost = cost_ns if callable(cost_ns) else (lambda k, c=cost_ns: c)
        self.prefix = [0]

    def rows_written(self) -> int:
        assert self.rec is not None
        status = self.rec.status()
        return self.rec.written * self.rows_per_dump + (status["rows_written"] or 0)

    def __call__(self) -> int:
        n = self.rows_written()
        while len(self.prefix) <= n:
            k = len(self.prefix) - 1
            self.prefix.append(self.prefix[-1] + self.cost(k))
        return self.base + self.prefix[n]


def test_an_abandoned_recording_leaves_only_a_temp_file(tmp_path: Path) -> None:
    clock = RowClock(10_000, 5000)
    rec = Recorder(tmp_path, COLUMNS, sync_thread=False, clock_ns=clock, wall_ns=fixed_wall)
    clock.rec = rec
    final = rec.start("crash", make_rows(5000), {})
    for _ in range(5):
        assert rec.step(clock() + 500_000)
    assert 0 < rec.status()["rows_written"] < 5000
    del rec  # abandoned half-way, as by a crash
    assert not final.exists()
    temps = [name for name in files(tmp_path) if name.endswith(".tmp")]
    assert temps == [f".{final.name}.{os.getpid()}.tmp"]
    assert list_recordings(tmp_path) == []
    # This process still runs: a new recorder leaves its temp file alone.
    assert Recorder(tmp_path, COLUMNS, sync_thread=False).stale_removed == 0


CRASH = """
import os, sys, time
from dmcd.runtime.recorder import Recorder
rec = Recorder(sys.argv[1], ["t", "x"], sync_thread=False)
path = rec.start("crash test", [(i * 1e-3, 0.1) for i in range(20000)], {})
for _ in range(3):
    rec.step(time.monotonic_ns() + 300_000)
print(path, rec.busy, flush=True)
os._exit(0)
"""


def test_a_crashed_process_leaves_no_recording_and_its_temp_is_removed(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-c", CRASH, str(tmp_path)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    final, busy = done.stdout.split()
    assert busy == "True"
    assert not Path(final).exists()
    (temp,) = files(tmp_path)
    assert temp.startswith(f".{Path(final).name}.") and temp.endswith(".tmp")
    assert (tmp_path / temp).stat().st_size > 0
    assert list_recordings(tmp_path) == []
    rec = Recorder(tmp_path, COLUMNS, sync_thread=False)
    assert rec.stale_removed == 1
    assert files(tmp_path) == []


# -- the queue ------------------------------------------------------------------------------


def test_the_queue_is_bounded_and_drops_the_oldest_waiting(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, ["t"], sync_thread=False, wall_ns=fixed_wall)
    paths = [rec.start(f"fault {i}", [(float(i),)], {}) for i in range(12)]
    status = rec.status()
    assert status["pending"] == 1 + rec_mod.MAX_PENDING == 9
    assert status["dropped"] == 3
    assert status["active"] == paths[0].name
    assert [e.split(":")[0] for e in status["errors"]] == [p.name for p in paths[1:4]]
    assert all("dropped" in e for e in status["errors"])
    drain(rec)
    assert files(tmp_path) == sorted(p.name for p in [paths[0], *paths[4:]])
    assert rec.status()["pending"] == 0 and rec.written == 9


def test_no_waiting_room(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, ["t"], max_pending=0, sync_thread=False, wall_ns=fixed_wall)
    first = rec.start("a", [(1.0,)], {})
    second = rec.start("b", [(2.0,)], {})
    assert rec.dropped == 1 and rec.errors[-1].startswith(second.name)
    drain(rec)
    assert files(tmp_path) == [first.name]


# -- failures -------------------------------------------------------------------------------


def test_a_directory_under_a_file_fails_the_recording_not_the_caller(
    tmp_path: Path, sync_thread: bool
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rec = Recorder(blocker / "sub", COLUMNS, sync_thread=sync_thread)
    rec.start("cannot write", make_rows(10), {})
    second = rec.start("neither", make_rows(10), {})
    if sync_thread:  # the create fails in the I/O thread: counted once it has tried
        assert rec.drain(10.0)
    else:
        assert rec.step(time.monotonic_ns() + 10**9) is False
    status = rec.status()
    assert (status["failed"], status["written"], status["pending"]) == (2, 0, 0)
    assert "creating failed: Not a directory" in status["errors"][0]
    assert status["errors"][1].startswith(second.name)
    rec.close()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_directory(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rec = Recorder(ro, COLUMNS, sync_thread=False)
        rec.start("read only", make_rows(10), {})
        drain(rec)
        assert rec.failed == 1 and "Permission denied" in rec.errors[0]
    finally:
        ro.chmod(0o700)


def test_disk_full_mid_file_removes_the_temp_and_goes_on(
    recorder: Recorder, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_write = os.write
    calls = itertools.count()

    def full(fd: int, data: Any) -> int:
        if next(calls) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", full)
    lost = recorder.start("disk full", make_rows(2000), {})
    kept = recorder.start("after", make_rows(50), {})
    drain(recorder)
    assert recorder.failed == 1 and recorder.written == 1
    assert recorder.errors[0] == f"{lost.name}: writing failed: No space left on device"
    assert files(tmp_path) == [kept.name]
    assert [r["file"] for r in recorder.recordings()] == [kept.name]


def test_a_failing_fsync_removes_the_temp(
    recorder: Recorder, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(fd: int) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(os, "fsync", broken)
    path = recorder.start("eio", make_rows(20), {})
    drain(recorder)
    assert recorder.errors[0] == f"{path.name}: syncing failed: Input/output error"
    assert files(tmp_path) == []


def test_any_exception_is_kept_not_raised(recorder: Recorder, tmp_path: Path) -> None:
    class Broken(list[tuple[float, ...]]):
        def __getitem__(self, index: Any) -> Any:
            raise RuntimeError("boom")

    path = recorder.start("broken rows", Broken([(1.0,)] * 10), {})
    drain(recorder)
    assert recorder.errors[0] == f"{path.name}: writing failed: RuntimeError: boom"
    assert files(tmp_path) == []


def test_close_abandons_what_is_not_written(tmp_path: Path, sync_thread: bool) -> None:
    rec = Recorder(tmp_path, COLUMNS, sync_thread=sync_thread)
    rec.start("a", make_rows(3000), {})
    rec.start("b", make_rows(10), {})
    rec.step(time.monotonic_ns() + 100_000)
    rec.close()
    assert files(tmp_path) == []
    assert not rec.busy


def test_with_the_io_thread_no_file_call_is_made_from_the_caller(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    caller = threading.get_ident()
    calls: list[tuple[str, int]] = []
    for name in ("open", "write", "fsync", "close", "replace", "unlink"):
        real = getattr(os, name)

        def spy(*args: Any, _real: Any = real, _name: str = name) -> Any:
            calls.append((_name, threading.get_ident()))
            return _real(*args)

        monkeypatch.setattr(os, name, spy)
    rec = Recorder(tmp_path, COLUMNS, wall_ns=fixed_wall)
    path = rec.start("off the thread", make_rows(2000), {})
    while rec.busy:  # the daemon's way: short steps
        rec.step(time.monotonic_ns() + 300_000)
        time.sleep(0.0005)
    monkeypatch.undo()
    rec.close()
    assert rec.written == 1 and path.exists()
    names = {name for name, _ in calls}
    assert {"open", "write", "fsync", "replace"} <= names
    assert all(ident != caller for _, ident in calls), calls[:5]


def test_a_stalled_disk_stalls_only_the_io_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    stalled = threading.Event()
    release = threading.Event()
    real_write = os.write

    def slow(fd: int, data: Any) -> int:
        stalled.set()
        release.wait(30.0)  # the disk does not answer
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", slow)
    rec = Recorder(tmp_path, COLUMNS, wall_ns=fixed_wall)
    rows = make_rows(30_000)  # ~10 MB of CSV: more than the I/O queue may hold
    path = rec.start("stalled", rows, {})
    try:
        for _ in range(3000):  # each step returns within its budget: none waits on the disk
            rec.step(time.monotonic_ns() + 1_000_000)
        assert stalled.wait(10.0)
        assert rec.busy
        status = rec.status()
        # formatting stopped at the queue's bound: the rest of the snapshot waits for room
        assert 0 < status["rows_written"] < len(rows)
        held = rec._active.nbytes if rec._active is not None else 0
        assert held <= (rec_mod.MAX_IO_CHUNKS + 2) * rec_mod.HAND_OVER_BYTES
    finally:
        release.set()
    drain(rec)
    rec.close()
    assert rec.written == 1 and rec.failed == 0
    assert same(read_recording(path)[2], rows)


# -- deadlines ------------------------------------------------------------------------------


def step_like_the_daemon(rec: Recorder, clock: RowClock, budget_ns: int) -> list[int]:
    """Step ``rec`` to the end, ``budget_ns`` per step; per step, the rows that ended after
    its deadline."""
    late_rows = []
    while rec.busy:
        clock.base += 500_000  # the cycle's own work between two steps
        deadline = clock() + budget_ns
        before = clock.rows_written()
        rec.step(deadline)
        after = clock.rows_written()
        clock()  # the prefix sums now reach ``after``
        ends = [clock.base + clock.prefix[k + 1] for k in range(before, after)]
        late_rows.append(sum(end > deadline for end in ends))
    assert rec.written == 1, rec.status()
    return late_rows


@pytest.mark.parametrize("cost_us", [2, 11, 40, 150, 700])
def test_a_step_ends_within_a_row_of_its_deadline(tmp_path: Path, cost_us: int) -> None:
    """At a constant cost per row, a step runs past its deadline by less than a row."""
    n = 2000 if cost_us < 500 else 50
    clock = RowClock(cost_us * 1000, n)
    rec = Recorder(tmp_path, COLUMNS, sync_thread=False, clock_ns=clock)
    clock.rec = rec
    rec.start("deadline", make_rows(n), {})
    late_rows = step_like_the_daemon(rec, clock, 500_000)
    if cost_us < 500:
        assert max(late_rows) == 0
        assert len(late_rows) <= math.ceil(n / (500 // cost_us)) + 5  # no step wasted
    else:  # a row costs more than a step's budget: one row per few steps, late by < 1 row
        assert max(late_rows) == 1
        assert len(late_rows) < 10 * n


@pytest.mark.parametrize("seed", range(4))
def test_a_step_with_varying_cost_overruns_by_few_rows(tmp_path: Path, seed: int) -> None:
    """Rows costing 3 to 90 µs at random: the batches shrink toward the deadline, so the
    rows that end after it are few."""
    rng = random.Random(seed)
    costs = [rng.choice((3_000, 10_000, 30_000, 90_000)) for _ in range(3000)]
    clock = RowClock(lambda k: costs[k], len(costs))
    rec = Recorder(tmp_path, COLUMNS, sync_thread=False, clock_ns=clock)
    clock.rec = rec
    rec.start("varying", make_rows(len(costs)), {})
    late_rows = step_like_the_daemon(rec, clock, 500_000)
    assert max(late_rows) <= 6 < MAX_BATCH_ROWS
    assert sorted(late_rows)[len(late_rows) * 9 // 10] <= 1


def test_a_step_past_its_deadline_does_nothing(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, COLUMNS, sync_thread=False)
    rec.start("late", make_rows(10), {})
    assert rec.step(time.monotonic_ns() - 1) is True
    assert files(tmp_path) == []  # not even the temp file
    assert rec.step(0) is True
    drain(rec)
    assert rec.written == 1


def test_an_idle_step_is_false_at_once(tmp_path: Path) -> None:
    def no_clock() -> int:
        raise AssertionError("an idle step must not read the clock")

    rec = Recorder(tmp_path, COLUMNS, sync_thread=False, clock_ns=no_clock)
    assert rec.step(0) is False and rec.step(2**62) is False


# -- the state directory --------------------------------------------------------------------


def test_resolve_state_dir_order(tmp_path: Path) -> None:
    env = {
        "STATE_DIRECTORY": f"{tmp_path}/systemd:{tmp_path}/second",
        "XDG_STATE_HOME": str(tmp_path / "xdg"),
        "HOME": str(tmp_path / "home"),
    }
    assert resolve_state_dir(str(tmp_path / "conf"), env) == tmp_path / "conf"
    assert resolve_state_dir("", env) == tmp_path / "systemd"
    del env["STATE_DIRECTORY"]
    assert resolve_state_dir("", env) == tmp_path / "xdg" / "dmcd"
    env["XDG_STATE_HOME"] = "relative/state"  # not absolute: ignored, as the XDG spec says
    assert resolve_state_dir("", env) == tmp_path / "home" / ".local" / "state" / "dmcd"
    del env["XDG_STATE_HOME"]
    env["STATE_DIRECTORY"] = ""
    assert resolve_state_dir("", env) == tmp_path / "home" / ".local" / "state" / "dmcd"
    assert not (tmp_path / "second").exists()


def test_resolve_state_dir_creates_it_0750(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        path = resolve_state_dir("", {"XDG_STATE_HOME": str(tmp_path / "a" / "b")})
    finally:
        os.umask(umask)
    assert path.is_dir() and path.stat().st_mode & 0o777 == 0o750
    assert resolve_state_dir(str(path), {}) == path  # exists: fine
    assert resolve_state_dir("", {"XDG_STATE_HOME": str(tmp_path / "c")}, create=False)
    assert not (tmp_path / "c").exists()


def test_resolve_state_dir_names_the_path_it_cannot_create(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match=r"cannot create .*'.*/file/dmcd' \(from \$XDG_STATE"):
        resolve_state_dir("", {"XDG_STATE_HOME": str(blocker)})
    with pytest.raises(ConfigError, match=r"'.*/file' \(from daemon.state_dir\) exists and is"):
        resolve_state_dir(str(blocker), {})


# -- the benchmark: python -m tests.test_recorder ---------------------------------------------


def _percentile(values: Sequence[int], q: float) -> int:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def bench_once(
    directory: Path,
    rows: list[tuple[float, ...]],
    period_ns: int,
    budget_ns: int,
    sync_thread: bool,
) -> dict[str, float]:
    """One dump stepped like the daemon: sleep to each period's start, then one step with a
    budget of ``budget_ns`` from the moment it is entered."""
    rec = Recorder(directory, COLUMNS, sync_thread=sync_thread)
    overruns: list[int] = []
    inside: list[int] = []
    cpu_over: list[int] = []
    late: list[int] = []
    t0 = time.monotonic_ns()
    path = rec.start("bench", rows, {"cycle": 0})
    start_cost = time.monotonic_ns() - t0
    k = 0
    while rec.busy:
        k += 1
        due = t0 + k * period_ns
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) / 1e9)
        entered = time.monotonic_ns()
        cpu = time.thread_time_ns()
        late.append(max(0, entered - due))
        rec.step(entered + budget_ns)
        left = time.monotonic_ns()
        cpu_over.append(time.thread_time_ns() - cpu - budget_ns)
        inside.append(left - entered)
        overruns.append(left - entered - budget_ns)
    total = time.monotonic_ns() - t0
    assert rec.written == 1, rec.status()
    path.unlink()
    rec.close()
    return {
        "total_ms": total / 1e6,
        "steps": len(inside),
        "cpu_ms": sum(inside) / 1e6,
        "start_us": start_cost / 1e3,
        "worst_over_us": max(overruns) / 1e3,
        "p99_over_us": _percentile(overruns, 0.99) / 1e3,
        "worst_step_us": max(inside) / 1e3,
        "worst_cpu_over_us": max(cpu_over) / 1e3,
        "worst_late_us": max(late) / 1e3,
        "p99_late_us": _percentile(late, 0.99) / 1e3,
        "row_us": rec._row_ns / 1e3,
    }


def bench_idle(cycles: int, period_ns: int) -> dict[str, float]:
    """The same sleep loop with no recorder: the machine's own wake-up lateness."""
    late = []
    t0 = time.monotonic_ns()
    for k in range(1, cycles + 1):
        due = t0 + k * period_ns
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) / 1e9)
        late.append(max(0, time.monotonic_ns() - due))
    return {"worst_late_us": max(late) / 1e3, "p99_late_us": _percentile(late, 0.99) / 1e3}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tests.test_recorder",
        description=(
            "Time a flight recording of SECONDS × RATE rows of the runner's columns, written in "
            "steps of BUDGET µs, one per period, as the daemon's cycle thread would."
        ),
    )
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0, help="rows per second (Hz)")
    parser.add_argument("--budget-us", type=float, default=500.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--dir", type=Path, default=None, help="default: a temp dir in .")
    args = parser.parse_args(argv)
    import tempfile

    n = round(args.seconds * args.rate)
    period_ns = round(1e9 / args.rate)
    budget_ns = round(args.budget_us * 1e3)
    rows = make_rows(n, seed=3)
    with tempfile.TemporaryDirectory(dir=args.dir or ".") as where:
        directory = Path(where)
        print(
            f"{n} rows × {len(COLUMNS)} columns, {args.budget_us:g} µs per step every "
            f"{period_ns / 1e3:g} µs, in {directory.resolve()} (python {sys.version.split()[0]})"
        )
        idle = bench_idle(n // 2, period_ns)
        print(
            f"no recorder: wake-up late p99 {idle['p99_late_us']:.0f} µs, "
            f"worst {idle['worst_late_us']:.0f} µs"
        )
        for sync_thread in (True, False):
            runs = [
                bench_once(directory, rows, period_ns, budget_ns, sync_thread)
                for _ in range(args.repeat)
            ]
            mode = "sync thread" if sync_thread else "inline sync"
            for r in runs:
                print(
                    f"{mode}: {r['total_ms']:.0f} ms in {r['steps']:.0f} steps "
                    f"({r['cpu_ms']:.0f} ms inside, {r['row_us']:.1f} µs/row, start() "
                    f"{r['start_us']:.0f} µs); overrun past the deadline p99 "
                    f"{r['p99_over_us']:.0f} µs, worst {r['worst_over_us']:.0f} µs (in this "
                    f"thread's CPU time: worst {r['worst_cpu_over_us']:.0f} µs); "
                    f"wake-up late p99 {r['p99_late_us']:.0f} µs, worst {r['worst_late_us']:.0f} µs"
                )
            print(
                f"{mode}: median total {statistics.median(r['total_ms'] for r in runs):.0f} ms,"
                f" median worst overrun "
                f"{statistics.median(r['worst_over_us'] for r in runs):.0f} µs"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
