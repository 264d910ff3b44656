"""The floor of the real-time cycle: what this machine allows any 1 kHz loop, with no dmcd in it.

Runs dmcd's absolute-deadline loop (deadlines ``t_0 + k·T``, ``clock_nanosleep`` with
``TIMER_ABSTIME``, passed deadlines skipped as ``RealTimeClock.wait_next`` does) for
``--seconds`` each, one run after the other, under SCHED_FIFO ``--priority`` and mlockall:

- ``c-empty``: ``bench/floor.c`` (compiled with gcc into a temp dir), nothing in the loop;
- ``c-spin``: the same, busy-spinning ``--spin-us`` after each wake (a cycle's work);
- ``py-empty``: dmcd's own ``RealTimeClock`` and ``rt.apply`` (FIFO, mlockall, frozen GC)
  in a Python subprocess, nothing in the loop;
- ``py-spin``: the same with the busy-spin.

For each: cycles, wake-up jitter p50/p99/p99.9/max, deadlines skipped and the share on
time, 1 − skipped/(cycles + skipped) (``missed_ratio`` in ``bench_realtime.py``).

    python bench/bench_floor.py [--seconds 60] [--period-ms 1.0] [--spin-us 250]
                                [--priority 80] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from dmcd.errors import ConfigError
from dmcd.runtime import rt
from dmcd.runtime.clock import RealTimeClock, period_to_ns

HERE = Path(__file__).resolve().parent
C_SOURCE = HERE / "floor.c"
RUNS = ("c-empty", "c-spin", "py-empty", "py-spin")
COMPILE_TIMEOUT_S = 120.0
# A run ends on its own after its deadlines have passed (skips included): the rest is start-up.
RUN_MARGIN_S = 60.0


def progress(message: str) -> None:
    print(f"bench_floor: {message}", file=sys.stderr, flush=True)


def compile_floor(tmp: Path) -> Path | None:
    """``floor.c`` built into ``tmp``; ``None`` if there is no gcc."""
    gcc = shutil.which("gcc")
    if gcc is None:
        return None
    exe = tmp / "floor"
    cmd = [gcc, "-O2", "-Wall", "-Wextra", "-o", str(exe), str(C_SOURCE)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
    if done.returncode != 0:
        raise RuntimeError(f"gcc failed ({done.returncode}):\n{done.stderr}")
    return exe


def run_child(name: str, cmd: list[str], timeout_s: float) -> tuple[dict[str, Any], list[str]]:
    """Run one loop to its end: its JSON counters (last stdout line) and its warnings."""
    # subprocess.run kills the child on a timeout and on any exception (Ctrl-C included).
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    if done.returncode != 0 or not done.stdout.strip():
        detail = "\n".join(lines[-20:])
        raise RuntimeError(f"{name} failed (exit {done.returncode}):\n{detail}")
    warnings = [line.removeprefix("warning: ") for line in lines]
    for w in warnings:
        progress(f"{name}: warning: {w}")
    counters: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return counters, warnings


def summarise(
    name: str,
    counters: dict[str, Any],
    warnings: list[str],
    jitter_ns: np.ndarray[Any, np.dtype[np.int64]],
    period_ns: int,
    spin_us: float,
    wall_s: float,
) -> dict[str, Any]:
    cycles, skipped = int(counters["cycles"]), int(counters["skipped"])
    if len(jitter_ns) != cycles:
        raise RuntimeError(f"{name}: {len(jitter_ns)} jitters for {cycles} cycles")
    us = jitter_ns.astype(np.float64) / 1e3
    qs = np.percentile(us, [50.0, 99.0, 99.9]) if cycles else np.zeros(3)
    p50, p99, p999 = (round(float(v), 3) for v in qs)
    worst = np.sort(us)[-5:][::-1] if cycles else us
    return {
        "name": name,
        "spin_us": spin_us,
        "cycles": cycles,
        "skipped": skipped,
        "overruns": int(counters["overruns"]),
        "on_time": 1.0 - skipped / (cycles + skipped) if cycles else 0.0,
        "jitter_p50_us": p50,
        "jitter_p99_us": p99,
        "jitter_p999_us": p999,
        "jitter_max_us": float(us.max()) if cycles else 0.0,
        "jitter_worst5_us": [round(float(v), 1) for v in worst],
        "cycles_over_period": int(np.count_nonzero(jitter_ns > period_ns)),
        "fifo_priority": counters["fifo_priority"],
        "memory_locked": counters["memory_locked"],
        "wall_s": round(wall_s, 2),
        "warnings": warnings,
    }


def measure(args: argparse.Namespace, period_ns: int, deadlines: int) -> dict[str, Any]:
    spin_ns = round(args.spin_us * 1e3)
    timeout_s = args.seconds + RUN_MARGIN_S
    runs: list[dict[str, Any]] = []
    not_run: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="bench_floor.") as tmp_name:
        tmp = Path(tmp_name)
        exe = compile_floor(tmp)
        if exe is None:
            progress("gcc not found: the C runs (c-empty, c-spin) are skipped")
        for i, name in enumerate(RUNS, 1):
            spin = spin_ns if name.endswith("-spin") else 0
            out = tmp / f"{name}.bin"
            if name.startswith("c-"):
                if exe is None:
                    not_run[name] = "gcc not found"
                    continue
                cmd = [str(exe), str(period_ns), str(spin), str(deadlines)]
                cmd += [str(args.priority), str(out)]
            else:
                cmd = [sys.executable, str(Path(__file__).resolve()), "--child"]
                cmd += ["--period-ms", repr(args.period_ms), "--spin-us", repr(spin / 1e3)]
                cmd += ["--deadlines", str(deadlines), "--priority", str(args.priority)]
                cmd += ["--out", str(out)]
            progress(f"[{i}/{len(RUNS)}] {name}: {args.seconds:g} s, spin {spin / 1e3:g} µs ...")
            start = time.monotonic()
            counters, warnings = run_child(name, cmd, timeout_s)
            wall = time.monotonic() - start
            jitter = np.fromfile(out, dtype=np.int64)
            r = summarise(name, counters, warnings, jitter, period_ns, spin / 1e3, wall)
            runs.append(r)
            progress(
                f"[{i}/{len(RUNS)}] {name}: {r['cycles']} cycles, {r['skipped']} skipped,"
                f" max {r['jitter_max_us']:.0f} µs, {100 * r['on_time']:.2f} % on time"
            )
    return {
        "seconds": args.seconds,
        "period_ms": args.period_ms,
        "spin_us": args.spin_us,
        "priority": args.priority,
        "deadlines": deadlines,
        "runs": runs,
        "not_run": not_run,
    }


def child(args: argparse.Namespace) -> int:
    """The Python loop, in its own process so that FIFO, mlockall and the frozen GC stay there."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C ends it at once, no traceback
    n: int = args.deadlines
    spin_ns = round(args.spin_us * 1e3)
    jitter = array("q", bytes(8 * n))  # preallocated: nothing grows inside the loop
    clock = RealTimeClock(args.period_ms / 1e3)
    if clock.sleep_mechanism != "clock_nanosleep":
        print(f"warning: sleeping with {clock.sleep_mechanism}", file=sys.stderr)
    # as the daemon does: build first, then FIFO, mlockall and the GC frozen, last
    report = rt.apply(args.priority or None, lock=True, freeze=True)
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr)
    wait_next, now = clock.wait_next, time.monotonic_ns
    cycles = skipped = overruns = 0
    clock.start()
    while True:
        timing = wait_next()
        if timing.k >= n:  # the end: count only the skipped deadlines among the first n
            skipped += timing.skipped - (timing.k - n)
            break
        jitter[cycles] = timing.jitter_ns
        cycles += 1
        if timing.skipped:
            overruns += 1
            skipped += timing.skipped
        if spin_ns:
            end = timing.start_ns + spin_ns
            while now() < end:
                pass
    rt.thaw_gc()
    with open(args.out, "wb") as f:
        jitter[:cycles].tofile(f)
    counters = {
        "cycles": cycles,
        "skipped": skipped,
        "overruns": overruns,
        "fifo_priority": report.fifo_priority,
        "memory_locked": report.memory_locked,
    }
    print(json.dumps(counters))
    return 0


def table(result: dict[str, Any]) -> str:
    rows = [
        "| run | cycles | jitter p50 | p99 | p99.9 | max | skipped | on time |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["runs"]:
        rows.append(
            f"| {r['name']} | {r['cycles']} | {r['jitter_p50_us']:.1f} µs"
            f" | {r['jitter_p99_us']:.1f} µs | {r['jitter_p999_us']:.1f} µs"
            f" | {r['jitter_max_us']:.0f} µs | {r['skipped']} | {100 * r['on_time']:.2f} % |"
        )
    for name, why in result["not_run"].items():
        rows.append(f"| {name} | not run: {why} | | | | | | |")
    return "\n".join(rows)


def _on_sigterm(signum: int, frame: object) -> NoReturn:
    raise SystemExit(128 + signum)  # unwinds like Ctrl-C: children killed, temp dir removed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="per run (default 60)")
    parser.add_argument("--period-ms", type=float, default=1.0, help="default 1.0")
    parser.add_argument("--spin-us", type=float, default=250.0, help="spin runs (default 250)")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO; 0: none")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--deadlines", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    try:
        period_ns = period_to_ns(args.period_ms / 1e3)
    except ConfigError as e:
        parser.error(str(e))
    if args.child:
        return child(args)
    if not args.seconds > 0:
        parser.error("--seconds must be > 0")
    if not 0 <= args.spin_us * 1e3 < period_ns:
        parser.error("--spin-us must be in [0, period)")
    top = os.sched_get_priority_max(os.SCHED_FIFO)
    if not 0 <= args.priority <= top:
        parser.error(f"--priority must be in [0, {top}]")
    deadlines = max(1, round(args.seconds * 1e9 / period_ns))
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        result = measure(args, period_ns, deadlines)
    except KeyboardInterrupt:
        progress("interrupted")
        return 130
    except (RuntimeError, subprocess.TimeoutExpired) as e:
        progress(f"error: {e}")
        return 1
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
