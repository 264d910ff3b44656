"""Best-effort real-time set-up of the cycle's thread: SCHED_FIFO, mlockall, a frozen GC.

SCHED_FIFO and the timer slack belong to the calling thread (call them from the cycle's);
the memory lock and the garbage collector to the whole process. Each step that the system
does not permit gives a warning (returned, never raised): the daemon then runs with more
jitter, and says so. Under the systemd unit the scheduler is already FIFO
(``CPUSchedulingPolicy=``), and ``LimitRTPRIO=``/``LimitMEMLOCK=`` let an unprivileged
process do the rest itself.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
import platform
import resource
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from dmcd.errors import ConfigError

# <linux/prctl.h>
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30

# <sys/mman.h>: MCL_CURRENT and MCL_FUTURE on Linux; powerpc, sparc and alpha differ.
_MCL = (0x2000, 0x4000) if platform.machine().startswith(("ppc", "sparc", "alpha")) else (1, 2)
MCL_CURRENT, MCL_FUTURE = _MCL


@dataclass(frozen=True, slots=True)
class RtReport:
    """What the real-time set-up applied, and why not where it did not."""

    fifo_priority: int | None
    """The SCHED_FIFO priority in force, or ``None`` (normal scheduling)."""
    memory_locked: bool
    gc_frozen: bool
    timer_slack_ns: int | None = None
    warnings: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict[str, object]:
        return {
            "fifo_priority": self.fifo_priority,
            "timer_slack_ns": self.timer_slack_ns,
            "memory_locked": self.memory_locked,
            "gc_frozen": self.gc_frozen,
            "warnings": list(self.warnings),
        }


@functools.cache
def _libc() -> ctypes.CDLL | None:
    # find_library runs ldconfig: once per process is enough.
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _prctl(libc: ctypes.CDLL, option: int, arg2: int = 0) -> int:
    # prctl is variadic: pass every argument as a full unsigned long.
    zero = ctypes.c_ulong(0)
    return int(libc.prctl(ctypes.c_int(option), ctypes.c_ulong(arg2), zero, zero, zero))


def fifo_priority() -> int | None:
    """The calling thread's SCHED_FIFO priority, or ``None`` if it is not SCHED_FIFO."""
    if not hasattr(os, "sched_getscheduler"):
        return None
    if os.sched_getscheduler(0) != os.SCHED_FIFO:
        return None
    return int(os.sched_getparam(0).sched_priority)


def set_fifo(priority: int) -> str | None:
    """Put the calling thread under SCHED_FIFO at ``priority``; a warning if not permitted.

    A priority outside the system's FIFO range is a configuration error (raised).
    """
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this system: normal scheduling, expect jitter"
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if isinstance(priority, bool) or not isinstance(priority, int) or not lo <= priority <= hi:
        raise ConfigError(f"realtime priority must be an integer in [{lo}, {hi}], got {priority!r}")
    if fifo_priority() == priority:
        return None  # already applied (e.g. by systemd's CPUSchedulingPolicy=)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        shown = "unlimited" if limit == resource.RLIM_INFINITY else str(limit)
        return (
            f"SCHED_FIFO priority {priority} not permitted ({e.strerror}; RLIMIT_RTPRIO is"
            f" {shown}): normal scheduling, expect more jitter (set LimitRTPRIO= in the unit"
            " or grant CAP_SYS_NICE)"
        )
    return None


def reset_scheduler() -> None:
    """Back to the normal scheduler (SCHED_OTHER) for the calling thread."""
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def timer_slack_ns() -> int | None:
    """The calling thread's timer slack in ns (``None`` where it cannot be read)."""
    libc = _libc()
    if libc is None:
        return None
    value = _prctl(libc, PR_GET_TIMERSLACK)
    return value if value >= 0 else None


def set_timer_slack(slack_ns: int = 1) -> str | None:
    """Shrink the timer slack (Linux default 50 µs) by which a normal thread's sleeps may end late.

    SCHED_FIFO threads have none; this matters when FIFO was not permitted (it halves
    the median wake-up latency on a normal thread). ``slack_ns`` ≥ 1 (0 means "default").
    """
    if isinstance(slack_ns, bool) or not isinstance(slack_ns, int) or slack_ns < 1:
        raise ConfigError(f"timer slack must be an integer ≥ 1 ns, got {slack_ns!r}")
    libc = _libc()
    if libc is None:
        return "timer slack not set: libc not found"
    if _prctl(libc, PR_SET_TIMERSLACK, slack_ns) != 0:
        return f"timer slack not set: prctl failed ({os.strerror(ctypes.get_errno())})"
    return None


def reset_timer_slack() -> None:
    """Back to the thread's default timer slack."""
    libc = _libc()
    if libc is not None:
        _prctl(libc, PR_SET_TIMERSLACK, 0)


def lock_memory() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page faults in the cycle; a warning if not.

    Not attempted under a finite ``RLIMIT_MEMLOCK`` unless root: with ``MCL_FUTURE`` an
    allocation past the limit would fail later, inside the loop, instead of now.
    """
    soft = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
        return (
            f"memory not locked: RLIMIT_MEMLOCK is {soft} bytes, and with MCL_FUTURE a later"
            " allocation past it would fail (set LimitMEMLOCK=infinity in the unit)"
        )
    libc = _libc()
    if libc is None:
        return "memory not locked: libc not found"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"memory not locked: mlockall failed ({os.strerror(err)})"
    return None


def unlock_memory() -> None:
    """``munlockall()``: undo ``lock_memory``."""
    libc = _libc()
    if libc is not None:
        libc.munlockall()


def freeze_gc() -> None:
    """Collect once, move every object made so far out of the collector's sight, disable it.

    Call it last in start-up, once the clock, the statistics, the bus and the server are
    built: what start-up leaves young would otherwise make the first collection slow.
    From then on nothing collects inside the cycle; the daemon's :class:`Collector` runs
    every generation between cycles, each when the time left allows it.
    """
    gc.collect()
    gc.freeze()
    gc.disable()


GC_EVERY_S = (0.1, 5.0, 30.0)
"""How often each generation (0, 1, 2) is collected by :class:`Collector`, at most. The
young one often: its cost is per object in it, and each cycle adds one (its telemetry
row, a tuple the collector examines once; ~0.3 µs each on the reference VM)."""
GC_MARGIN_NS = 100_000
"""A collection starts only with twice its estimated cost plus this much time left."""
GC_RECENT = 256
"""Collections per generation whose cost :meth:`Collector.as_dict` summarises."""
GC_FIRST_ESTIMATE_NS = 150_000
"""A generation's cost until one collection of it has been measured."""


class Collector:
    """The collector's generations, run between cycles in the time left before the next
    deadline (the GC is disabled after :func:`freeze_gc`: nothing collects otherwise).

    A due generation runs only when twice its estimated cost (the last measured, raised at
    once by a costlier run and lowered by a quarter of the difference by a cheaper one)
    plus :data:`GC_MARGIN_NS` fits; otherwise it waits for a cycle with room (counted in
    ``deferred``; each refusal lowers the estimate by 1/16, down to the lower median of
    its recent costs, so that a run the host preempted cannot keep it from running for
    good, while one that truly costs more than the time left never overruns) while a
    younger due one that fits runs instead. Collecting a generation
    collects the younger ones too. Generation 2 frees the cyclic garbage that survives the
    younger collections (after ``gc.freeze`` it holds only what was made since)."""

    def __init__(
        self,
        period_s: float,
        every_s: tuple[float, float, float] = GC_EVERY_S,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.every = tuple(max(1, round(s / period_s)) for s in every_s)
        self.due_k = list(self.every)  # the cycle from which each generation is due
        self.cost_ns = [GC_FIRST_ESTIMATE_NS] * 3
        self.last_ns = [0, 0, 0]
        self.max_ns = [0, 0, 0]
        self.collections = [0, 0, 0]
        self.freed = [0, 0, 0]  # unreachable objects found (cyclic garbage), per generation
        self.deferred = 0  # calls in which a due generation found too little time
        self.recent: tuple[deque[int], ...] = tuple(deque(maxlen=GC_RECENT) for _ in range(3))
        self.floor_ns = [0, 0, 0]  # the lower median of the recent costs: the decay's floor
        self._clock_ns = clock_ns
        self._summary: dict[str, object] | None = None  # as_dict's, until the next run

    def run(self, k: int, time_left_ns: int) -> int:
        """At cycle ``k`` with ``time_left_ns`` before the next deadline: the oldest due
        generation that fits is collected; returns it, or -1 when none ran."""
        due_k = self.due_k
        if k < due_k[0] and k < due_k[1] and k < due_k[2]:
            return -1
        for gen in (2, 1, 0):
            if k < due_k[gen]:
                continue
            if time_left_ns < 2 * self.cost_ns[gen] + GC_MARGIN_NS:
                self.deferred += 1
                # down by 1/16 per refusal: one run the host preempted (a cost far above
                # its true one) must not keep the generation from ever running again; but
                # never below its usual cost (the lower median of its recent runs), or a
                # generation that truly needs more than the spare time would run anyway
                cost = self.cost_ns[gen]
                self.cost_ns[gen] = max(cost - (cost >> 4), self.floor_ns[gen])
                continue
            clock = self._clock_ns
            started = clock()
            found = gc.collect(gen)
            took = clock() - started
            est = self.cost_ns[gen]
            self.cost_ns[gen] = took if took > est else est - ((est - took) >> 2)
            self.last_ns[gen] = took
            self.max_ns[gen] = max(self.max_ns[gen], took)
            self.collections[gen] += 1
            self.freed[gen] += found
            recent = self.recent[gen]
            recent.append(took)
            self.floor_ns[gen] = sorted(recent)[(len(recent) - 1) // 2]  # rare: ≤ 256 values
            self._summary = None
            for younger in range(gen + 1):
                due_k[younger] = k + self.every[younger]
            return gen
        return -1

    def as_dict(self) -> dict[str, object]:
        """Counters and costs per generation (µs; p50/p99 over the last GC_RECENT); built
        again only after a collection (status may ask every cycle)."""
        if self._summary is None:

            def pct(gen: int, q: float) -> float:
                ordered = sorted(self.recent[gen])
                return ordered[round(q * (len(ordered) - 1))] / 1e3 if ordered else 0.0

            self._summary = {
                "collections": list(self.collections), "freed": list(self.freed),
                "p50_us": [pct(g, 0.5) for g in range(3)],
                "p99_us": [pct(g, 0.99) for g in range(3)],
                "max_us": [n / 1e3 for n in self.max_ns],
            }  # fmt: skip
        return {**self._summary, "deferred": self.deferred}


def thaw_gc() -> None:
    """Undo ``freeze_gc``: the frozen objects are tracked again and the collector enabled."""
    gc.unfreeze()
    gc.enable()


def apply(priority: int | None, lock: bool = True, freeze: bool = True) -> RtReport:
    """Every step asked for, in order (FIFO, timer slack, memory lock, GC freeze), as one report.

    The timer slack is set to 1 ns only when FIFO was not applied (FIFO has none).
    """
    warnings: list[str] = []
    if priority is not None:
        w = set_fifo(priority)
        if w is not None:
            warnings.append(w)
    if fifo_priority() is None:
        w = set_timer_slack(1)
        if w is not None:
            warnings.append(w)
    locked = False
    if lock:
        w = lock_memory()
        if w is None:
            locked = True
        else:
            warnings.append(w)
    if freeze:
        freeze_gc()
    return RtReport(
        fifo_priority=fifo_priority(),
        memory_locked=locked,
        gc_frozen=freeze,
        timer_slack_ns=timer_slack_ns(),
        warnings=tuple(warnings),
    )
