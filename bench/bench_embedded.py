"""Benchmark: the embedded simulation's machine cycle (simulated drives in the daemon's process).

``dmcd run`` with ``drives.bus: virtual`` runs the master, python-can virtual buses and the
simulated EPOS3 drives and carts in one process and one thread: the whole of it has to fit
the period. This times ``Machine.cycle(t)`` whole (master, transport, simulated drives and
plants), built as ``dmcd run`` builds it (``open_machine``, an ``Axis`` per pair, one
``Machine``), in lockstep (cycle k at t = k·T, no clock), for

- ``1``: one default axis alone on its virtual bus (``bench_axes.machine_config(1)``);
- ``3``: ``config/sim-3axis.yaml`` (x and y on vcan0, z on vcan1);

each ``hot`` (cycles back to back: caches warm) and ``sleep`` (``--sleep-ms``, 0.5 ms by
default, slept between cycles as in real time: the vCPU halts and the caches go cold).
Every timed run starts a move of every axis (each by its own limits). GC as in the daemon:
frozen after start-up, disabled inside a run, collected between runs. Percentiles are over
every timed cycle of every run (µs); the per-run p50s are in the JSON.

``--daemon N``: instead, ``N`` runs of the real daemon, ``dmcd run --config
config/sim-3axis.yaml`` (a subprocess of this checkout, on a socket in a temporary
directory, at 1 kHz in real time): a synchronised move of every axis (x 0.01, y 0.04,
z −0.03 m: 2.6 s), ``wait settled``, then ``status``: per run its ``cycle`` figures
(``compute_p50_ns``, ``compute_p99_ns``, ``skipped``, ...) and whether the supervisor
latched anything (a fault on any axis).

``--fingerprint``: instead, the md5 of every cart's state after each of 1500 lockstep
cycles of the 3-axis machine with a move of every axis (and of each axis's telemetry
rows): the same digest before and after a change means the same floats, bit for bit.

    python bench/bench_embedded.py [--axes 1,3] [--modes hot,sleep] [--runs 10]
                                   [--cycles 1000] [--sleep-ms 0.5] [--json]
    python bench/bench_embedded.py --daemon 5 [--json]
    python bench/bench_embedded.py --fingerprint
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_axes import (
    HOLD_CYCLES,
    build_machine,
    check_healthy,
    machine_config,
    move_distance_m,
    percentiles_us,
    start_moves,
)

from dmcd.machine_config import load_machine
from dmcd.runtime import rt
from dmcd.runtime.backends import MachineBackend, open_machine
from dmcd.runtime.machine import Machine
from dmcd.schema import MachineConfig

CONFIG_3AXIS = Path(__file__).resolve().parent.parent / "config" / "sim-3axis.yaml"
MODES = ("hot", "sleep")
WARMUP_CYCLES = 500
FINGERPRINT_CYCLES = 1500


def config_for(n_axes: int) -> MachineConfig:
    """1: one default axis on its own virtual bus; 3: config/sim-3axis.yaml as shipped."""
    if n_axes == 3:
        return load_machine(CONFIG_3AXIS)
    if n_axes == 1:
        return machine_config(1, "virtual")
    raise ValueError(f"axes must be 1 or 3, got {n_axes}")


def open_built(n_axes: int) -> tuple[MachineConfig, MachineBackend, Machine]:
    mc = config_for(n_axes)
    mb = open_machine(mc)  # set up over SDO and enabled, in lockstep
    return mc, mb, build_machine(mc, mb)


def moves_per_axis(machine: Machine, duration_s: float, sign: float) -> None:
    """Every axis a move by its own limits (one that lasts ``duration_s`` on the first)."""
    start_moves(machine, move_distance_m(machine, duration_s) * 0.5, sign)


def run_cycles(machine: Machine, k0: int, n: int, sleep_s: float) -> list[int]:
    """``n`` cycles from cycle ``k0``: the ns of each ``Machine.cycle``."""
    period = machine.period
    clock = time.perf_counter_ns
    sleep = time.sleep
    out = [0] * n
    for i in range(n):
        t = (k0 + i) * period
        started = clock()
        machine.cycle(t)
        out[i] = clock() - started
        machine.after_cycle(t)
        if sleep_s:
            sleep(sleep_s)
    return out


def measure(n_axes: int, mode: str, runs: int, cycles: int, sleep_ms: float) -> dict[str, Any]:
    mc, mb, machine = open_built(n_axes)
    sleep_s = sleep_ms / 1e3 if mode == "sleep" else 0.0
    try:
        k = 0
        run_cycles(machine, k, HOLD_CYCLES, 0.0)
        k += HOLD_CYCLES
        moves_per_axis(machine, 0.9 * WARMUP_CYCLES * mc.period_s, 1.0)
        run_cycles(machine, k, WARMUP_CYCLES, sleep_s)
        k += WARMUP_CYCLES
        check_healthy(machine)
        pooled: list[int] = []
        run_p50: list[float] = []
        sign = -1.0
        rt.freeze_gc()
        try:
            for _ in range(runs):
                gc.collect()  # between runs, never inside one
                moves_per_axis(machine, 0.9 * cycles * mc.period_s, sign)
                sign = -sign
                got = run_cycles(machine, k, cycles, sleep_s)
                k += cycles
                run_p50.append(statistics.median(got) / 1e3)
                pooled.extend(got)
        finally:
            rt.thaw_gc()
        check_healthy(machine)
    finally:
        mb.close()
    return {
        "axes": n_axes,
        "mode": mode,
        "sleep_ms": sleep_ms if mode == "sleep" else 0.0,
        "runs": runs,
        "cycles": cycles,
        "cycle_us": percentiles_us(pooled),
        "run_p50_us": {
            "median": statistics.median(run_p50),
            "min": min(run_p50),
            "max": max(run_p50),
        },
    }


def fingerprint() -> str:
    """The md5 of the 3-axis machine's plant states and telemetry over a lockstep run."""
    mc, mb, machine = open_built(3)
    digest = hashlib.md5()
    try:
        carts = [mb.axes[a.name].cart for a in mc.axes]
        k = 0
        for phase, (n, sign) in enumerate(((HOLD_CYCLES, 0.0), (FINGERPRINT_CYCLES, 1.0))):
            if phase:
                moves_per_axis(machine, 0.9 * n * mc.period_s, sign)
            for _ in range(n):
                t = k * machine.period
                machine.cycle(t)
                machine.after_cycle(t)
                k += 1
                for cart in carts:
                    assert cart is not None
                    digest.update(repr((cart.state(), cart.encoder_counts())).encode())
        check_healthy(machine)
        for axis in machine.order:
            digest.update(repr(axis.ring.snapshot()).encode())
    finally:
        mb.close()
    return digest.hexdigest()


def daemon_run(root: Path) -> dict[str, Any]:
    """One run of the real daemon (see the module docstring): its status after the move."""
    from tests.test_daemon import Rpc, running

    with (
        tempfile.TemporaryDirectory() as tmp,
        running(Path(tmp), "--config", str(CONFIG_3AXIS), "--set", f"daemon.state_dir={tmp}/state",
                pythonpath=root) as (_, path),
    ):  # fmt: skip
        rpc = Rpc(path, timeout_s=60.0)
        try:
            rpc.call("move", positions={"x": 0.01, "y": 0.04, "z": -0.03})
            settled = rpc.call("wait", until="settled", timeout=30)
            status: dict[str, Any] = rpc.call("status")["result"]
        finally:
            rpc.close()
    faults = {n: a.get("fault") for n, a in status["axes"].items() if a.get("fault")}
    return {"cycle": status["cycle"], "settled": "result" in settled, "faults": faults,
            "state": status["state"]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--axes", default="1,3", help="comma-separated: 1 and/or 3")
    parser.add_argument("--modes", default=",".join(MODES), help="hot,sleep")
    parser.add_argument("--runs", type=int, default=10, help="timed runs per configuration")
    parser.add_argument("--cycles", type=int, default=1000, help="timed cycles per run")
    parser.add_argument("--sleep-ms", type=float, default=0.5, help="between cycles (sleep)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--fingerprint", action="store_true",
                        help="print the md5 of a 3-axis lockstep run's states instead")  # fmt: skip
    parser.add_argument("--daemon", type=int, default=0, metavar="N",
                        help="instead: N runs of the real daemon: status after a move")  # fmt: skip
    args = parser.parse_args(argv)
    if args.daemon:
        root = Path(__file__).resolve().parent.parent
        runs = []
        for _ in range(args.daemon):
            runs.append(daemon_run(root))
            c = runs[-1]["cycle"]
            print(f"daemon: compute p50 {c['compute_p50_ns'] / 1e3:.0f} µs, p99 "
                  f"{c['compute_p99_ns'] / 1e3:.0f} µs, skipped {c['skipped']}, settled "
                  f"{runs[-1]['settled']}, faults {runs[-1]['faults']}", file=sys.stderr,
                  flush=True)  # fmt: skip
        print(json.dumps(runs, indent=2) if args.json else "\n".join(
            f"compute p50 {r['cycle']['compute_p50_ns'] / 1e3:.0f} µs p99 "
            f"{r['cycle']['compute_p99_ns'] / 1e3:.0f} µs skipped {r['cycle']['skipped']} "
            f"settled {r['settled']} faults {r['faults']}" for r in runs))  # fmt: skip
        return 0
    if args.fingerprint:
        print(fingerprint())
        return 0
    counts = [int(x) for x in args.axes.split(",") if x.strip()]
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if any(m not in MODES for m in modes) or args.runs < 1 or args.cycles < 1:
        parser.error("--modes from hot,sleep; --runs and --cycles at least 1")
    results = []
    for n in counts:
        for mode in modes:
            r = measure(n, mode, args.runs, args.cycles, args.sleep_ms)
            c = r["cycle_us"]
            print(f"{n} axes, {mode}: p50 {c['p50']:.1f} µs, p99 {c['p99']:.1f} µs",
                  file=sys.stderr, flush=True)  # fmt: skip
            results.append(r)
    report = {
        "python": platform.python_version(),
        "command": " ".join(["python", "bench/bench_embedded.py", *(argv or sys.argv[1:])]),
        "results": results,
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print("| axes | mode | cycle p50 (µs) | cycle p99 (µs) | per-run p50 min–max (µs) |")
        print("|---:|---|---:|---:|---:|")
        for r in results:
            c, p = r["cycle_us"], r["run_p50_us"]
            print(f"| {r['axes']} | {r['mode']} | {c['p50']:.1f} | {c['p99']:.1f} "
                  f"| {p['min']:.1f}–{p['max']:.1f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
