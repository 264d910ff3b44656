"""The clocks of the one control loop: lockstep (simulated time) and real time (absolute deadlines).

Both hand the runner the same ``CycleTiming`` for cycle ``k``, whose deadline is
``t_0 + k·T`` computed as a product (never a running sum, so it never drifts). The real-time
clock sleeps to each deadline with ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)``; when
the cycle before overran past deadlines, those are skipped (counted in ``skipped``), never
run late in a bunch to catch up. ``CycleStats`` keeps per-cycle jitter and compute time in
a preallocated ring; its percentiles are computed on demand, outside the cycle.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import sys
import time
from array import array
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from dmcd.errors import ConfigError

NS_PER_S = 1_000_000_000

# <time.h> on Linux (every architecture): the clock id and the flag for an absolute deadline.
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1

Sleeper = Callable[[int], None]
"""Sleeps until an absolute deadline in ns on the clock that ``now_ns`` reads."""


@dataclass(frozen=True, slots=True)
class CycleTiming:
    """When cycle ``k`` was due and when it started, in ns on the clock's time base.

    ``jitter_ns`` = start − deadline (the wake-up latency; ≥ 0 unless a sleeper wakes
    early). ``skipped`` counts the deadlines passed over before this one because the
    previous cycle overran them (0 on time).
    """

    k: int
    deadline_ns: int
    start_ns: int
    jitter_ns: int
    skipped: int


class CycleClock(Protocol):
    """What the runner needs of a clock: the period, a start, and the next cycle's timing."""

    @property
    def period_s(self) -> float: ...

    @property
    def period_ns(self) -> int: ...

    def start(self) -> None: ...

    def wait_next(self) -> CycleTiming: ...

    def time_s(self, k: int) -> float: ...

    def now_ns(self) -> int: ...


def period_to_ns(period_s: float) -> int:
    """The period in whole ns; ``ConfigError`` unless it is a whole number of ns in (0, 1] s."""
    if isinstance(period_s, bool) or not isinstance(period_s, (int, float)):
        raise ConfigError(f"period_s must be a number of seconds, got {period_s!r}")
    if not 0.0 < period_s <= 1.0:
        raise ConfigError(f"period_s must be in (0, 1] s, got {period_s!r}")
    period_ns = round(float(period_s) * NS_PER_S)
    if abs(period_ns / NS_PER_S - period_s) > 1e-15:
        raise ConfigError(f"period_s must be a whole number of ns, got {period_s!r}")
    return period_ns


class LockstepClock:
    """Simulated time: ``wait_next`` returns at once with ``t_k = k·T`` exactly, no jitter.

    ``now_ns`` is the current cycle's deadline (the simulated present), so code that
    budgets work between cycles behaves the same in lockstep and in real time.
    """

    __slots__ = ("_k", "_period_ns", "_period_s")

    def __init__(self, period_s: float) -> None:
        self._period_ns = period_to_ns(period_s)
        self._period_s = float(period_s)
        self._k = -1  # the cycle last returned

    @property
    def period_s(self) -> float:
        return self._period_s

    @property
    def period_ns(self) -> int:
        return self._period_ns

    def start(self) -> None:
        """Time 0 is the first cycle's deadline."""
        self._k = -1

    def wait_next(self) -> CycleTiming:
        k = self._k + 1
        self._k = k
        t = k * self._period_ns
        return CycleTiming(k, t, t, 0, 0)

    def time_s(self, k: int) -> float:
        """``k·T`` in s, the time the core is given for cycle ``k``."""
        return k * self._period_s

    def now_ns(self) -> int:
        return max(self._k, 0) * self._period_ns


class SkippingClock(LockstepClock):
    """A lockstep clock whose host stalls on cue: deadlines skipped as a real-time clock
    skips them after an overrun, in simulated time (repeatable, no wall clock).

    ``skips`` maps a deadline ``k`` to how many deadlines are skipped from it on: the
    cycle after ``k − 1`` is then ``k + n``, with ``skipped = n`` (a stall of n periods,
    as ``RealTimeClock`` reports it). ``skip_next(n)`` schedules a stall for the next
    cycle at run time. Jitter stays 0; ``time_s(k)`` is still ``k·T``.
    """

    __slots__ = ("_skips",)

    def __init__(self, period_s: float, skips: Mapping[int, int] | None = None) -> None:
        super().__init__(period_s)
        self._skips: dict[int, int] = {}
        for k, n in (skips or {}).items():
            self._add(k, n)

    def _add(self, k: int, n: int) -> None:
        if type(k) is not int or k < 0:
            raise ValueError(f"skips: a deadline must be an int >= 0, got {k!r}")
        if type(n) is not int or n < 1:
            raise ValueError(f"skips[{k}] must be an int >= 1 deadlines, got {n!r}")
        self._skips[k] = n

    @property
    def k(self) -> int:
        """The cycle last returned (−1 before the first)."""
        return self._k

    def skip_next(self, n: int) -> None:
        """The next cycle comes ``n`` deadlines late (``skipped = n``)."""
        self._add(self._k + 1, n)

    def wait_next(self) -> CycleTiming:
        k = self._k + 1
        skipped = self._skips.pop(k, 0)
        k += skipped
        self._k = k
        t = k * self._period_ns
        return CycleTiming(k, t, t, 0, skipped)


class _Timespec(ctypes.Structure):
    # struct timespec on 64-bit Linux (time_t and long are both 64 bits; on a 32-bit
    # libc whose time_t is 32 bits both are 32 bits, which still matches until 2038).
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


def clock_nanosleep_sleeper() -> Sleeper | None:
    """A sleeper on ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` from libc via ctypes.

    ``None`` where it is unavailable (not Linux, no libc found). The ``timespec`` is
    allocated once; an interrupted sleep (``EINTR``, e.g. a signal handler) is resumed
    to the same absolute deadline, so it neither drifts nor wakes early.
    """
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = (
        ctypes.c_int,
        ctypes.c_int,
        ctypes.POINTER(_Timespec),
        ctypes.POINTER(_Timespec),
    )
    fn.restype = ctypes.c_int
    ts = _Timespec()
    ref = ctypes.byref(ts)

    def sleep_until(deadline_ns: int) -> None:
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, NS_PER_S)
        while True:
            # clock_nanosleep returns the error number itself; it does not set errno.
            rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, ref, None)
            if rc == 0:
                return
            if rc != errno.EINTR:
                raise OSError(rc, f"clock_nanosleep: {os.strerror(rc)}")

    return sleep_until


def relative_sleeper(now_ns: Callable[[], int]) -> Sleeper:
    """The fallback: ``time.sleep`` for the time left until the deadline, as ``now_ns`` reads it."""

    def sleep_until(deadline_ns: int) -> None:
        remaining = deadline_ns - now_ns()
        if remaining > 0:
            time.sleep(remaining / NS_PER_S)

    return sleep_until


class RealTimeClock:
    """Absolute deadlines ``t_0 + k·T`` on CLOCK_MONOTONIC; overruns skip deadlines.

    ``sleeper`` and ``now_ns`` are injectable for tests. By default ``now_ns`` is
    ``time.monotonic_ns`` (CLOCK_MONOTONIC on Linux) and the sleeper is
    ``clock_nanosleep`` with ``TIMER_ABSTIME``, or ``time.sleep`` on the remaining time
    where that is unavailable. An injected ``now_ns`` without a sleeper gets the
    ``time.sleep`` fallback reading that ``now_ns``. ``sleep_mechanism`` says which.
    """

    __slots__ = (
        "_k",
        "_now",
        "_period_ns",
        "_period_s",
        "_sleep",
        "_t0_ns",
        "sleep_mechanism",
    )

    def __init__(
        self,
        period_s: float,
        sleeper: Sleeper | None = None,
        now_ns: Callable[[], int] | None = None,
    ) -> None:
        self._period_ns = period_to_ns(period_s)
        self._period_s = float(period_s)
        self._now: Callable[[], int] = time.monotonic_ns if now_ns is None else now_ns
        if sleeper is not None:
            self._sleep = sleeper
            self.sleep_mechanism = "injected"
        else:
            native = clock_nanosleep_sleeper() if now_ns is None else None
            if native is not None:
                self._sleep = native
                self.sleep_mechanism = "clock_nanosleep"
            else:
                self._sleep = relative_sleeper(self._now)
                self.sleep_mechanism = "time.sleep"
        self._t0_ns: int | None = None
        self._k = -1  # the cycle last returned

    @property
    def period_s(self) -> float:
        return self._period_s

    @property
    def period_ns(self) -> int:
        return self._period_ns

    @property
    def t0_ns(self) -> int | None:
        """The deadline of cycle 0 (``None`` before ``start``)."""
        return self._t0_ns

    def start(self) -> None:
        """Cycle 0 is due one period from now."""
        self._t0_ns = self._now() + self._period_ns
        self._k = -1

    def wait_next(self) -> CycleTiming:
        """Sleep until the next deadline and say when it was due and when it began.

        If the next deadline has already passed (the previous cycle overran), it and
        every other passed deadline are skipped: ``k`` jumps to the first deadline still
        in the future and ``skipped`` says how many were passed over. A wake-up a period
        or more late (the process was stopped or descheduled in its sleep) likewise runs
        the cycle of the last deadline passed, the others skipped: ``t = k·T`` is never
        more than a period behind the time the cycle runs at.
        """
        t0 = self._t0_ns
        if t0 is None:
            raise RuntimeError("RealTimeClock.wait_next() before start()")
        period = self._period_ns
        k = self._k + 1
        deadline = t0 + k * period
        skipped = 0
        now = self._now()
        if now > deadline:
            k_next = (now - t0) // period + 1  # the first deadline after now
            skipped = k_next - k
            k = k_next
            deadline = t0 + k * period
        self._sleep(deadline)
        start = self._now()
        if start - deadline >= period:  # stopped or descheduled in the sleep: those passed too
            late = (start - deadline) // period
            k += late
            skipped += late
            deadline += late * period
        self._k = k
        return CycleTiming(k, deadline, start, start - deadline, skipped)

    def behind(self) -> bool:
        """Is now a period or more past the deadline of the cycle last returned? (False
        before the first.) The process was stopped or descheduled after its wake-up: a
        SYNC sent now latches the drives' encoders that long after ``k·T``, the time the
        core is given for the cycle (``CanopenDrives.sync_late``)."""
        t0 = self._t0_ns
        k = self._k
        if t0 is None or k < 0:
            return False
        return self._now() - (t0 + k * self._period_ns) >= self._period_ns

    def time_s(self, k: int) -> float:
        """``k·T`` in s since cycle 0's deadline: the time the core is given for cycle ``k``."""
        return k * self._period_s

    def now_ns(self) -> int:
        return self._now()

    def next_deadline_ns(self) -> int:
        """The deadline of the cycle after the last one returned (for budgeting work between)."""
        if self._t0_ns is None:
            raise RuntimeError("RealTimeClock.next_deadline_ns() before start()")
        return self._t0_ns + (self._k + 1) * self._period_ns


_QUANTILES = (50.0, 99.0, 99.9)
_QUANTILE_KEYS = ("p50", "p99", "p999")

BIN_NS = 1_000
"""Histogram resolution: 1 µs bins up to :data:`LINEAR_NS`; percentiles to within a bin."""
LINEAR_NS = 10_000_000
_LINEAR_BINS = LINEAR_NS // BIN_NS
_LOG_BASE = LINEAR_NS.bit_length()  # from 10 ms up: one bin per power of two
_BINS = _LINEAR_BINS + 64 - _LOG_BASE + 1


def _bin(x: int) -> int:
    """The histogram bin of ``x`` ns (negative: bin 0; 10 ms and beyond: power-of-2 bins)."""
    if x < LINEAR_NS:
        return x // BIN_NS if x > 0 else 0
    return _LINEAR_BINS + int(x).bit_length() - _LOG_BASE  # int(): a numpy integer too


def _bin_value(b: int) -> float:
    """The value a bin stands for: its centre (the centre of [2^k, 2^(k+1)) beyond 10 ms)."""
    if b < _LINEAR_BINS:
        return (b + 0.5) * BIN_NS
    return 1.5 * 2.0 ** (b - _LINEAR_BINS + _LOG_BASE - 1)


class CycleStats:
    """Per-cycle start jitter and compute time (ns) in a preallocated ring, plus counters.

    ``record`` is O(1) and allocates nothing: two ``array('q')`` rings of ``size``
    entries, a histogram of each ring's contents (1 µs bins to 10 ms, then one per power of
    two) updated as entries enter and leave, a write index, the counters and the worst
    values since the start. ``summary`` reads the percentiles over the ring (the last
    ``size`` cycles) off the histograms in tens of µs, to within one bin of numpy's
    (1 µs below 10 ms), where a sort of the 65 536 entries took 0.7 ms between two cycles;
    the ring itself stays exact, for ``jitter_ns()`` and the max.
    """

    __slots__ = (
        "_compute",
        "_compute_hist",
        "_i",
        "_jitter",
        "_jitter_hist",
        "cycles",
        "overruns",
        "size",
        "skipped",
        "worst_compute_ns",
        "worst_jitter_ns",
    )

    def __init__(self, size: int = 65536) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"size must be an int ≥ 1 entries, got {size!r}")
        self.size = size
        self._jitter = array("q", bytes(8 * size))
        self._compute = array("q", bytes(8 * size))
        self._jitter_hist = array("q", bytes(8 * _BINS))
        self._compute_hist = array("q", bytes(8 * _BINS))
        self._i = 0
        self.cycles = 0
        self.overruns = 0  # cycles that followed an overrun (skipped > 0)
        self.skipped = 0  # deadlines skipped in all
        self.worst_jitter_ns = 0
        self.worst_compute_ns = 0
        # numpy's first cumsum/searchsorted/max cost ~0.5 ms more than the next: do them now,
        # at start-up (before the GC is frozen), not in the first ``status`` between cycles
        warm = np.frombuffer(self._jitter_hist, dtype=np.int64)[:4]
        _quantiles(np.cumsum(warm + 1), 4, 0, 1)
        int(warm.max()), int(warm.min())

    def record(self, jitter_ns: int, compute_ns: int, skipped: int) -> None:
        """One cycle: its start jitter, the time it computed, the deadlines skipped before it."""
        i = self._i
        jh, ch = self._jitter_hist, self._compute_hist
        old_j, old_c = self._jitter[i], self._compute[i]
        # the ring's checked stores first: a value it refuses leaves the histograms alone
        self._jitter[i] = jitter_ns
        self._compute[i] = compute_ns
        if self.cycles >= self.size:  # the ring is full: the entry overwritten leaves
            jh[_bin(old_j)] -= 1
            ch[_bin(old_c)] -= 1
        jh[_bin(jitter_ns)] += 1
        ch[_bin(compute_ns)] += 1
        i += 1
        self._i = 0 if i == self.size else i
        self.cycles += 1
        if skipped:
            self.overruns += 1
            self.skipped += skipped
        if jitter_ns > self.worst_jitter_ns:
            self.worst_jitter_ns = jitter_ns
        if compute_ns > self.worst_compute_ns:
            self.worst_compute_ns = compute_ns

    def reset(self) -> None:
        """Forget everything recorded (the rings are reused, not reallocated)."""
        self._i = 0
        self.cycles = self.overruns = self.skipped = 0
        self.worst_jitter_ns = self.worst_compute_ns = 0
        for hist in (self._jitter_hist, self._compute_hist):
            np.frombuffer(hist, dtype=np.int64)[:] = 0

    def window(self) -> int:
        """How many of the last cycles the ring holds."""
        return min(self.cycles, self.size)

    def jitter_ns(self) -> npt.NDArray[np.int64]:
        """A copy of the held jitters, oldest first."""
        return self._ordered(self._jitter)

    def compute_ns(self) -> npt.NDArray[np.int64]:
        """A copy of the held compute times, oldest first."""
        return self._ordered(self._compute)

    def _ordered(self, ring: array[int]) -> npt.NDArray[np.int64]:
        data = np.frombuffer(ring, dtype=np.int64)
        if self.cycles <= self.size:
            return data[: self.cycles].copy()
        return np.concatenate((data[self._i :], data[: self._i]))

    def summary(self) -> dict[str, float | int]:
        """Counters, and p50/p99/p99.9/max of jitter and compute time (ns) over the ring.

        Percentiles interpolate between ranks as numpy's default does, with each ranked
        value read as its bin's centre: within :data:`BIN_NS` of numpy's for values in
        [0, 10 ms), and never outside the ring's min and max. ``*_max_ns`` is exact, over
        the ring; ``*_worst_ns`` over every cycle since the start. ``missed_ratio`` =
        deadlines skipped / deadlines due. With nothing recorded the percentiles are 0.
        """
        n = self.window()
        out: dict[str, float | int] = {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "missed_ratio": self.skipped / (self.cycles + self.skipped) if self.cycles else 0.0,
            "window": n,
        }
        for name, ring, hist, worst in (
            ("jitter", self._jitter, self._jitter_hist, self.worst_jitter_ns),
            ("compute", self._compute, self._compute_hist, self.worst_compute_ns),
        ):
            if n:
                held = np.frombuffer(ring, dtype=np.int64)[:n]
                top, bottom = int(held.max()), int(held.min())
                cum = np.cumsum(np.frombuffer(hist, dtype=np.int64))
                quantiles = _quantiles(cum, n, bottom, top)
                for key, value in zip(_QUANTILE_KEYS, quantiles, strict=True):
                    out[f"{name}_{key}_ns"] = value
                out[f"{name}_max_ns"] = top
            else:
                for key in _QUANTILE_KEYS:
                    out[f"{name}_{key}_ns"] = 0.0
                out[f"{name}_max_ns"] = 0
            out[f"{name}_worst_ns"] = worst
        return out


def _quantiles(cum: npt.NDArray[np.int64], n: int, bottom: int, top: int) -> list[float]:
    """The percentiles :data:`_QUANTILES` of ``n`` values in [bottom, top], from their
    cumulative histogram (negative values share bin 0: the min bounds what it stands for)."""
    # numpy's "linear" method: between the values of ranks floor(h) and ceil(h)
    hs = [(n - 1) * q / 100.0 for q in _QUANTILES]
    ranks = [r for h in hs for r in (int(h), min(int(h) + 1, n - 1))]
    bins = np.searchsorted(cum, ranks, side="right").tolist()
    values = [min(max(_bin_value(b), bottom), top) for b in bins]
    return [
        lo + (h - int(h)) * (hi - lo)
        for h, lo, hi in zip(hs, values[0::2], values[1::2], strict=True)
    ]
