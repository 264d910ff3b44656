"""The cycle's clocks, its statistics ring, sd_notify and the real-time set-up.

The real-time clock is tested on an injected fake time (deterministic: absolute
deadlines, jitter, overrun skipping); the short run on the real clock checks only the
cycle numbering, never timing (performance is for benchmarks).
"""

from __future__ import annotations

import gc
import itertools
import json
import os
import random
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tracemalloc
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dmcd.errors import ConfigError
from dmcd.runtime import rt
from dmcd.runtime.clock import (
    BIN_NS,
    LINEAR_NS,
    CycleStats,
    LockstepClock,
    RealTimeClock,
    clock_nanosleep_sleeper,
    period_to_ns,
)
from dmcd.server.sdnotify import Notifier, watchdog_interval_s

T_NS = 1_000_000  # 1 ms


class FakeTime:
    """A monotonic clock in ns that moves only when told: sleeping wakes ``latency`` late."""

    def __init__(self, start_ns: int = 5_000_000_123, latency_ns: int = 0) -> None:
        self.t = start_ns
        self.latency_ns = latency_ns
        self.sleeps: list[int] = []

    def now(self) -> int:
        return self.t

    def sleep_until(self, deadline_ns: int) -> None:
        self.sleeps.append(deadline_ns)
        if deadline_ns > self.t:
            self.t = deadline_ns + self.latency_ns

    def compute(self, ns: int) -> None:
        self.t += ns


def fake_clock(fake: FakeTime, period_s: float = 0.001) -> RealTimeClock:
    clock = RealTimeClock(period_s, sleeper=fake.sleep_until, now_ns=fake.now)
    assert clock.sleep_mechanism == "injected"
    return clock


# -- RealTimeClock on fake time -------------------------------------------------------


def test_deadlines_are_absolute_no_drift_over_10000_cycles() -> None:
    fake = FakeTime()
    clock = fake_clock(fake)
    rng = random.Random(1)
    clock.start()
    t0 = clock.t0_ns
    assert t0 == 5_000_000_123 + T_NS
    for i in range(10_000):
        fake.latency_ns = rng.randrange(0, 200_000)
        timing = clock.wait_next()
        assert timing.k == i
        assert timing.skipped == 0
        assert timing.deadline_ns == t0 + i * T_NS
        assert timing.start_ns == timing.deadline_ns + fake.latency_ns
        assert timing.jitter_ns == fake.latency_ns
        assert clock.next_deadline_ns() == t0 + (i + 1) * T_NS
        fake.compute(rng.randrange(0, 500_000))
    # the sleeper was only ever given the absolute deadlines themselves
    assert fake.sleeps == [t0 + i * T_NS for i in range(10_000)]
    assert clock.time_s(9_999) == 9_999 * 0.001


def test_no_drift_with_a_period_that_is_not_a_round_float() -> None:
    fake = FakeTime(latency_ns=3)
    clock = fake_clock(fake, period_s=0.000333333)
    clock.start()
    t0 = clock.t0_ns
    assert t0 is not None
    last = None
    for _ in range(10_000):
        last = clock.wait_next()
        fake.compute(100_000)
    assert last is not None
    assert last.deadline_ns == t0 + 9_999 * 333_333


def test_jitter_is_start_minus_deadline_and_may_be_negative() -> None:
    fake = FakeTime(latency_ns=37_000)
    clock = fake_clock(fake)
    clock.start()
    assert [clock.wait_next().jitter_ns for _ in range(3)] == [37_000] * 3

    early = FakeTime()

    def wakes_early(deadline_ns: int) -> None:
        early.t = deadline_ns - 1_500

    clock = RealTimeClock(0.001, sleeper=wakes_early, now_ns=early.now)
    clock.start()
    timing = clock.wait_next()
    assert timing.jitter_ns == -1_500
    assert timing.start_ns == timing.deadline_ns - 1_500


def test_overrun_of_3_5_periods_skips_3_deadlines_without_bunching() -> None:
    fake = FakeTime(latency_ns=20_000)
    clock = fake_clock(fake)
    stats = CycleStats(size=64)
    clock.start()
    t0 = clock.t0_ns
    assert t0 is not None
    timings = []
    for i in range(12):
        timing = clock.wait_next()
        timings.append(timing)
        compute = 3 * T_NS + T_NS // 2 if i == 5 else 100_000
        stats.record(timing.jitter_ns, compute, timing.skipped)
        fake.compute(compute)
    ks = [t.k for t in timings]
    assert ks == [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14]
    assert [t.skipped for t in timings] == [0] * 6 + [3] + [0] * 5
    after = timings[6]
    assert after.deadline_ns == t0 + 9 * T_NS
    assert after.jitter_ns == 20_000  # slept to the next future deadline, not run at once
    starts = [t.start_ns for t in timings]
    assert min(b - a for a, b in itertools.pairwise(starts)) >= T_NS  # no bunching
    assert all(t.deadline_ns == t0 + t.k * T_NS for t in timings)
    s = stats.summary()
    assert (s["cycles"], s["overruns"], s["skipped"]) == (12, 1, 3)
    assert s["missed_ratio"] == pytest.approx(3 / 15)


def test_a_cycle_ending_exactly_on_the_next_deadline_is_not_an_overrun() -> None:
    fake = FakeTime(latency_ns=10_000)
    clock = fake_clock(fake)
    clock.start()
    clock.wait_next()
    fake.compute(T_NS - 10_000)  # now == the next deadline
    timing = clock.wait_next()
    assert (timing.k, timing.skipped, timing.jitter_ns) == (1, 0, 0)


def test_a_wake_up_periods_late_runs_the_last_deadline_passed() -> None:
    """Stopped or descheduled in its sleep (SIGSTOP, the host): the cycle that runs is the
    one of the last deadline passed, those before it skipped, so that t = k·T is never a
    period behind (the core integrates over the skipped periods; with t of the first
    deadline it would take 40 ms of motion for one period's: a velocity spike)."""
    fake = FakeTime()
    clock = fake_clock(fake)
    clock.start()
    fake.latency_ns = 1_500_000  # woken 1.5 periods late
    first = clock.wait_next()
    assert (first.k, first.skipped, first.jitter_ns) == (1, 1, 500_000)
    fake.latency_ns = 0
    fake.compute(100_000)
    second = clock.wait_next()
    assert (second.k, second.skipped, second.jitter_ns) == (2, 0, 0)
    fake.latency_ns = 40_000_000 + 30_000  # a 40 ms stall in the sleep
    third = clock.wait_next()
    assert (third.k, third.skipped, third.jitter_ns) == (43, 40, 30_000)
    fake.latency_ns = T_NS - 1  # under a period late: an ordinary jitter
    fourth = clock.wait_next()
    assert (fourth.k, fourth.skipped, fourth.jitter_ns) == (44, 0, T_NS - 1)


def test_behind_says_when_the_cycle_is_a_period_past_its_deadline() -> None:
    """Stopped after its wake-up (a SIGSTOP between the sleep and the SYNC): the cycle
    runs on with its k, and ``behind`` says so once a whole period has passed since its
    deadline (``CanopenDrives.sync_late``: that SYNC's counts are not at k·T)."""
    fake = FakeTime()
    clock = fake_clock(fake)
    assert not clock.behind()  # not started
    clock.start()
    fake.compute(5 * T_NS)
    assert not clock.behind()  # started, no cycle yet (the start-up hold cycles)
    timing = clock.wait_next()  # overran: the first deadline still ahead, slept to
    assert (timing.k, timing.jitter_ns) == (5, 0) and not clock.behind()
    fake.compute(T_NS - 1)
    assert not clock.behind()
    fake.compute(1)
    assert clock.behind()
    fake.compute(40 * T_NS)  # the 40 ms stall of test_cross_process
    assert clock.behind()
    assert clock.wait_next().k == 47 and not clock.behind()  # the next cycle is on time


def test_start_puts_cycle_0_one_period_ahead_and_is_required() -> None:
    fake = FakeTime()
    clock = fake_clock(fake)
    with pytest.raises(RuntimeError, match="before start"):
        clock.wait_next()
    clock.start()
    timing = clock.wait_next()
    assert timing.deadline_ns == 5_000_000_123 + T_NS
    # a restart begins a new time base at k = 0
    fake.compute(10 * T_NS)
    clock.start()
    assert clock.wait_next().k == 0


@pytest.mark.parametrize("bad", [0, -0.001, 1.5, 1e-10 * 1.5, float("nan"), True, "0.001"])
def test_bad_periods_are_config_errors(bad: object) -> None:
    with pytest.raises(ConfigError, match="period_s"):
        period_to_ns(bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="period_s"):
        RealTimeClock(bad)  # type: ignore[arg-type]


# -- LockstepClock -------------------------------------------------------------------------


def test_lockstep_clock_returns_at_once_with_t_k_equal_k_T() -> None:
    clock = LockstepClock(0.001)
    clock.start()
    timings = [clock.wait_next() for _ in range(5)]
    assert [t.k for t in timings] == [0, 1, 2, 3, 4]
    assert [t.deadline_ns for t in timings] == [0, T_NS, 2 * T_NS, 3 * T_NS, 4 * T_NS]
    assert all(t.start_ns == t.deadline_ns and t.jitter_ns == 0 for t in timings)
    assert all(t.skipped == 0 for t in timings)
    assert clock.now_ns() == 4 * T_NS
    assert clock.time_s(3) == 3 * 0.001
    clock.start()
    assert clock.wait_next().k == 0


# -- the real clock: numbering only ----------------------------------------------------


def test_real_clock_200_cycles_number_and_deadlines_only() -> None:
    clock = RealTimeClock(0.001)
    if sys.platform.startswith("linux"):
        assert clock.sleep_mechanism == "clock_nanosleep"
    clock.start()
    t0 = clock.t0_ns
    assert t0 is not None
    prev = -1
    for _ in range(200):
        timing = clock.wait_next()
        assert timing.k > prev
        assert timing.k == prev + 1 + timing.skipped
        assert timing.deadline_ns - t0 == timing.k * T_NS
        assert timing.start_ns >= timing.deadline_ns  # an absolute sleep never wakes early
        prev = timing.k


def test_fallback_sleeper_with_an_injected_now() -> None:
    clock = RealTimeClock(0.001, now_ns=time.monotonic_ns)
    assert clock.sleep_mechanism == "time.sleep"
    clock.start()
    ks = [clock.wait_next().k for _ in range(5)]
    assert ks == sorted(set(ks))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="clock_nanosleep is Linux's")
def test_clock_nanosleep_resumes_after_eintr_to_the_same_deadline() -> None:
    sleep_until = clock_nanosleep_sleeper()
    assert sleep_until is not None
    hits = []
    old = signal.signal(signal.SIGALRM, lambda *_: hits.append(1))
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.002, 0.002)
        deadline = time.monotonic_ns() + 50_000_000
        sleep_until(deadline)
        woke = time.monotonic_ns()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, old)
    assert hits, "the timer signal never interrupted the sleep"
    assert woke >= deadline


# -- CycleStats ---------------------------------------------------------------------------


def _expected(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.percentile(values, [50, 99, 99.9])] + [float(values.max())]


def test_stats_percentiles_match_numpy() -> None:
    rng = np.random.default_rng(42)
    jitter = rng.integers(0, 400_000, 5_000)
    compute = rng.gamma(2.0, 50_000, 5_000).astype(np.int64)
    stats = CycleStats()
    for j, c in zip(jitter.tolist(), compute.tolist(), strict=True):
        stats.record(j, c, 0)
    s = stats.summary()
    got_j = [s["jitter_p50_ns"], s["jitter_p99_ns"], s["jitter_p999_ns"], s["jitter_max_ns"]]
    got_c = [s["compute_p50_ns"], s["compute_p99_ns"], s["compute_p999_ns"], s["compute_max_ns"]]
    # percentiles off the 1 µs histogram: within one bin of numpy's; the max exact
    assert got_j[:3] == pytest.approx(_expected(jitter)[:3], abs=BIN_NS)
    assert got_c[:3] == pytest.approx(_expected(compute)[:3], abs=BIN_NS)
    assert got_j[3] == int(jitter.max()) and got_c[3] == int(compute.max())
    assert s["window"] == s["cycles"] == 5_000
    assert (s["overruns"], s["skipped"], s["missed_ratio"]) == (0, 0, 0.0)
    assert s["jitter_worst_ns"] == int(jitter.max())
    assert np.array_equal(stats.jitter_ns(), jitter)


def test_stats_ring_wraps_and_keeps_the_last_entries() -> None:
    rng = np.random.default_rng(3)
    jitter = rng.integers(0, 1_000_000, 2_500)
    stats = CycleStats(size=1_000)
    for i, j in enumerate(jitter.tolist()):
        stats.record(j, i, 2 if i % 500 == 0 else 0)
    s = stats.summary()
    last = jitter[-1_000:]
    got = [s["jitter_p50_ns"], s["jitter_p99_ns"], s["jitter_p999_ns"], s["jitter_max_ns"]]
    # the histogram forgot the 1 500 entries the ring overwrote: only the last 1 000 count
    assert got[:3] == pytest.approx(_expected(last)[:3], abs=BIN_NS)
    assert got[3] == int(last.max())
    assert np.array_equal(stats.jitter_ns(), last)
    assert np.array_equal(stats.compute_ns(), np.arange(1_500, 2_500))
    assert (s["cycles"], s["window"]) == (2_500, 1_000)
    assert (s["overruns"], s["skipped"]) == (5, 10)
    assert s["jitter_worst_ns"] == int(jitter.max())  # since the start, not only the ring
    assert s["compute_worst_ns"] == 2_499
    stats.reset()
    assert stats.summary()["cycles"] == 0
    assert len(stats.jitter_ns()) == 0
    stats.record(5_000, 7_000, 0)  # after a reset, only what comes next counts
    s = stats.summary()  # one value: its bin's centre would exceed it, the max caps it
    assert s["jitter_p50_ns"] == 5_000.0 and s["compute_p999_ns"] == 7_000.0, s


def test_stats_percentiles_beyond_the_linear_range_and_below_zero() -> None:
    """Beyond 10 ms a bin spans a power of two: within it, and never above the max; an
    early wake (negative jitter) counts in the lowest bin."""
    rng = np.random.default_rng(7)
    far = rng.integers(LINEAR_NS, 40 * LINEAR_NS, 2_000)
    stats = CycleStats(size=4_096)
    for v in far.tolist():
        stats.record(v, -5, 0)
    s = stats.summary()
    for key, want in zip(("p50", "p99", "p999"), _expected(far), strict=False):
        got = s[f"jitter_{key}_ns"]
        assert want / 2 <= got <= 2 * want and got <= far.max(), (key, got, want)
    assert s["jitter_max_ns"] == int(far.max())
    assert s["compute_p50_ns"] == -5.0 and s["compute_max_ns"] == -5  # capped by the max


def test_stats_summary_tracks_numpy_over_a_long_wrapping_run() -> None:
    """Many wraps of a small ring, a drifting distribution: the histogram's counts follow
    the ring exactly (an entry leaves its bin when overwritten)."""
    rng = np.random.default_rng(11)
    stats = CycleStats(size=500)
    values = np.concatenate([rng.integers(k * 50_000, k * 50_000 + 90_000, 700) for k in range(9)])
    for i, v in enumerate(values.tolist()):
        stats.record(v, v // 2, 0)
        if i % 997 == 0 or i == len(values) - 1:
            held = values[max(0, i + 1 - 500) : i + 1]
            s = stats.summary()
            got = [s["jitter_p50_ns"], s["jitter_p99_ns"], s["jitter_p999_ns"]]
            assert got == pytest.approx(_expected(held)[:3], abs=BIN_NS), i
            assert s["compute_max_ns"] == int(held.max()) // 2


def test_stats_empty_summary_is_all_keys_and_plain_json() -> None:
    s = CycleStats(size=8).summary()
    json.dumps(s, allow_nan=False)
    assert s["cycles"] == 0 and s["jitter_p99_ns"] == 0.0 and s["compute_max_ns"] == 0
    full = CycleStats(size=8)
    full.record(1, 2, 0)
    assert set(full.summary()) == set(s)


def test_stats_record_allocates_nothing() -> None:
    stats = CycleStats(size=4_096)
    values = [(123_456 + i, 654_321 + i) for i in range(256)]
    for j, c in values:  # warm up
        stats.record(j, c, 0)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(40):
            for j, c in values:
                stats.record(j, c, 0)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 1_024


def test_stats_summary_is_warmed_up_at_construction() -> None:
    """numpy's first percentile imports modules (thousands of objects): not in the loop."""
    was_enabled = gc.isenabled()
    stats = CycleStats(size=1_000)
    for i in range(100):
        stats.record(i, i, 0)
    gc.disable()
    try:
        gc.collect(0)
        before = gc.get_count()[0]
        stats.summary()
        assert gc.get_count()[0] - before < 500
    finally:
        if was_enabled:
            gc.enable()


def test_stats_size_must_be_positive() -> None:
    with pytest.raises(ValueError, match="size"):
        CycleStats(size=0)


# -- sd_notify ------------------------------------------------------------------------------


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short directory under /tmp (AF_UNIX paths are limited to 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="dmcd-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _listener(address: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(2.0)
    return sock


def test_notifier_is_a_no_op_without_notify_socket() -> None:
    n = Notifier({})
    assert not n.enabled
    assert n.ready() is False
    assert n.status("holding") is False
    assert n.watchdog() is False
    assert n.stopping() is False
    assert n.watchdog_interval_s is None
    n.close()


def test_notifier_reads_os_environ_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier().enabled


def test_notifier_sends_to_a_path_socket(short_dir: Path) -> None:
    path = str(short_dir / "notify")
    server = _listener(path)
    try:
        with Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}) as n:
            assert n.enabled
            assert n.watchdog_interval_s == 2.0
            assert n.ready("holding at 0.050 m")
            assert server.recv(4096) == b"READY=1\nSTATUS=holding at 0.050 m"
            assert n.status("moving\nto 0.1")
            assert server.recv(4096) == b"STATUS=moving to 0.1"
            assert n.watchdog()
            assert server.recv(4096) == b"WATCHDOG=1"
            assert n.stopping()
            assert server.recv(4096) == b"STOPPING=1"
            assert n.notify("STATUS=a", "EXTEND_TIMEOUT_USEC=5000000")
            assert server.recv(4096) == b"STATUS=a\nEXTEND_TIMEOUT_USEC=5000000"
        assert n.ready() is False  # closed
    finally:
        server.close()


def test_notifier_sends_to_an_abstract_socket() -> None:
    name = f"dmcd-test-{uuid.uuid4().hex}"
    server = _listener("\0" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.enabled
        assert n.ready()
        assert server.recv(4096) == b"READY=1"
        n.close()
    finally:
        server.close()


def test_notifier_send_errors_return_false(short_dir: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(short_dir / "nobody-listens")})
    assert n.enabled
    assert n.ready() is False
    assert n.watchdog() is False
    n.close()
    assert not Notifier({"NOTIFY_SOCKET": "vsock:2:1234"}).enabled
    assert not Notifier({"NOTIFY_SOCKET": "@"}).enabled


def test_notifier_never_blocks_on_a_full_queue(short_dir: Path) -> None:
    path = str(short_dir / "full")
    server = _listener(path)  # never read
    try:
        n = Notifier({"NOTIFY_SOCKET": path})
        results = [n.watchdog() for _ in range(100_000)]
        assert results[0] is True
        assert False in results
        n.close()
    finally:
        server.close()


def test_watchdog_interval() -> None:
    me = str(os.getpid())
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": me}) == 0.5
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "x"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "y"}) is None


# -- real-time set-up ---------------------------------------------------------------------


def test_set_fifo_applies_or_warns_and_is_restored() -> None:
    before = os.sched_getscheduler(0)
    try:
        warning = rt.set_fifo(10)
        if warning is None:
            assert rt.fifo_priority() == 10
            assert rt.set_fifo(10) is None  # already so
        else:
            assert "SCHED_FIFO priority 10 not permitted" in warning
            assert rt.fifo_priority() is None
    finally:
        rt.reset_scheduler()
    assert os.sched_getscheduler(0) == before == os.SCHED_OTHER


def test_set_fifo_warns_when_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    warning = rt.set_fifo(80)
    assert warning is not None and "not permitted" in warning and "LimitRTPRIO" in warning


@pytest.mark.parametrize("bad", [0, 100, True, 1.5])
def test_set_fifo_rejects_priorities_outside_the_range(bad: object) -> None:
    with pytest.raises(ConfigError, match="priority"):
        rt.set_fifo(bad)  # type: ignore[arg-type]


def test_lock_memory_applies_or_warns_and_is_restored() -> None:
    try:
        warning = rt.lock_memory()
        assert warning is None or warning.startswith("memory not locked")
    finally:
        rt.unlock_memory()


def test_lock_memory_refuses_a_finite_limit_when_unprivileged(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(resource, "getrlimit", lambda _: (65_536, 65_536))
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    warning = rt.lock_memory()
    assert warning is not None and "65536 bytes" in warning and "LimitMEMLOCK" in warning


def test_timer_slack_set_and_reset() -> None:
    before = rt.timer_slack_ns()
    try:
        assert rt.set_timer_slack(1) is None
        assert rt.timer_slack_ns() == 1
    finally:
        rt.reset_timer_slack()
    assert rt.timer_slack_ns() == before
    with pytest.raises(ConfigError):
        rt.set_timer_slack(0)


def test_freeze_gc_then_thaw() -> None:
    was_enabled = gc.isenabled()
    try:
        rt.freeze_gc()
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        _ = [[i] for i in range(100)]
        gc.collect(0)  # as the daemon's Collector does between cycles
        assert gc.get_count()[0] == 0
    finally:
        rt.thaw_gc()
        if not was_enabled:
            gc.disable()
    assert gc.get_freeze_count() == 0


def test_apply_reports_what_it_did() -> None:
    was_enabled = gc.isenabled()
    try:
        report = rt.apply(20, lock=True, freeze=True)
        assert report.gc_frozen
        assert report.fifo_priority in (None, 20)
        assert (report.fifo_priority is None) == any("SCHED_FIFO" in w for w in report.warnings)
        assert report.memory_locked == (not any("memory" in w for w in report.warnings))
        json.dumps(report.as_dict())
    finally:
        rt.reset_scheduler()
        rt.reset_timer_slack()
        rt.unlock_memory()
        rt.thaw_gc()
        if not was_enabled:
            gc.disable()


_UNPRIVILEGED = """
import json, resource
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
resource.setrlimit(resource.RLIMIT_MEMLOCK, (65536, 65536))
from dmcd.runtime import rt
report = rt.apply(80, lock=True, freeze=True)
print(json.dumps(report.as_dict()))
"""

_DROP_CAPS = """
import ctypes, ctypes.util, os, sys
libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
PR_CAPBSET_DROP = 24
for cap in (14, 23):  # CAP_IPC_LOCK, CAP_SYS_NICE
    if libc.prctl(PR_CAPBSET_DROP, ctypes.c_ulong(cap), 0, 0, 0) != 0:
        sys.exit(77)
os.execv(sys.executable, [sys.executable, "-c", sys.argv[1]])
"""


def test_rt_steps_warn_instead_of_raising_when_not_permitted() -> None:
    """In a child without CAP_SYS_NICE/CAP_IPC_LOCK (dropped if root) and zero limits."""
    if os.geteuid() == 0:
        cmd = [sys.executable, "-c", _DROP_CAPS, _UNPRIVILEGED]
    else:
        cmd = [sys.executable, "-c", _UNPRIVILEGED]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    if proc.returncode == 77:
        pytest.skip("cannot drop capabilities here (no CAP_SETPCAP)")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["fifo_priority"] is None
    assert report["memory_locked"] is False
    assert report["gc_frozen"] is True
    assert report["timer_slack_ns"] == 1
    assert any("SCHED_FIFO priority 80 not permitted" in w for w in report["warnings"])
    assert any(w.startswith("memory not locked") for w in report["warnings"])
