"""Benchmark of the control core and the lockstep simulation (not a test).

- controller step: one ``ControlLoop.step`` (count decoding, observer, reference sample,
  P-PI cascade, C^N split), replayed on the encoder counts of a real Figure 3 run, timed
  call by call with ``time.perf_counter_ns``; also for P-PI-PI with the abg observer;
- plant step: one ``Cart.step`` (a 1 ms period) at the default substeps and at 32;
- lockstep: the whole Figure 3 run (runner + direct backend + plant + core + telemetry),
  wall time against simulated time.

Percentiles are over all timed calls of a run; every figure is the median of ``--runs``
runs (a shared machine is noisy), with the spread of the per-run values.

    python bench/bench_control.py [--runs 5] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

from dmcd.config import apply_overrides
from dmcd.plant import Cart
from dmcd.runtime.scenarios import FIG3, SCENARIOS
from dmcd.runtime.simulate import build_loop, simulate
from dmcd.schema import Config
from dmcd.trajectory import plan


def percentile(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def timed_calls(calls: Callable[[], list[int]]) -> dict[str, float]:
    """p50/p99/max (µs) of the per-call times that ``calls`` returns in ns."""
    gc.collect()
    gc.disable()  # as the daemon will: no collection inside the cycle
    try:
        ns = sorted(float(x) for x in calls())
    finally:
        gc.enable()
    return {"p50_us": ns[len(ns) // 2] / 1e3, "p99_us": percentile(ns, 0.99) / 1e3,
            "max_us": ns[-1] / 1e3}  # fmt: skip


def controller_calls(config: Config) -> Callable[[], list[int]]:
    """Replays the counts of a Figure 3 run through a fresh loop, timing each step."""
    x0, x1 = FIG3
    counts_col = simulate(config, x1, x0)
    mpc = config.drives.mechanics().metres_per_count
    # the encoders as the loop saw them (x = (a + b + 1)/2 · mpc, so a = b = x/mpc − 1/2)
    xs = counts_col.rows
    ix = counts_col.columns.index("x")
    counts = [round(row[ix] / mpc - 0.5) for row in xs]
    traj = plan(x0, x1, config.move.limits(), config.move.profile)
    period = config.period_s

    def run() -> list[int]:
        loop = build_loop(config)
        loop.follow(traj, 0.0, traj.duration, x1)
        clock = time.perf_counter_ns
        out = []
        for k, c in enumerate(counts):
            t = k * period
            t0 = clock()
            loop.step(t, c, c)
            out.append(clock() - t0)
        return out

    return run


def plant_calls(config: Config, substeps: int) -> Callable[[], list[int]]:
    params = apply_overrides(config, [f"plant.substeps={substeps}"]).plant

    def run() -> list[int]:
        cart = Cart(params, 0.05)
        clock = time.perf_counter_ns
        out = []
        for k in range(5000):
            # opposed preload with a slow in-step drive: contacts closed, cart sliding
            tau = 0.02 if (k // 500) % 2 else -0.02
            t0 = clock()
            cart.step(tau + 0.025, tau - 0.025, config.period_s)
            out.append(clock() - t0)
        return out

    return run


def lockstep(config: Config) -> dict[str, float]:
    x0, x1 = FIG3
    gc.collect()
    start = time.perf_counter()
    result = simulate(config, x1, x0)
    wall = time.perf_counter() - start
    simulated = result.metrics["simulated_s"]
    return {"cycle_us": wall / result.metrics["cycles"] * 1e6, "x_real_time": simulated / wall}


def median_of(runs: list[dict[str, float]]) -> dict[str, Any]:
    keys = runs[0].keys()
    out: dict[str, Any] = {k: statistics.median(r[k] for r in runs) for k in keys}
    out["spread"] = {k: [min(r[k] for r in runs), max(r[k] for r in runs)] for k in keys}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="runs per figure (median reported)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    base = apply_overrides(Config(), ["drives.bus=direct"])  # bench_bus.py times the bus
    ppipi = SCENARIOS["ppipi"].config(base)
    cases: dict[str, Callable[[], dict[str, float]]] = {}
    ctrl = controller_calls(base)
    ctrl3 = controller_calls(ppipi)
    cases["controller step, P-PI + difference observer + split"] = lambda: timed_calls(ctrl)
    cases["controller step, P-PI-PI + abg observer + split"] = lambda: timed_calls(ctrl3)
    subs = base.plant.substeps
    p_default, p_fine = plant_calls(base, subs), plant_calls(base, 4 * subs)
    cases[f"plant step, 1 ms at {subs} substeps (default)"] = lambda: timed_calls(p_default)
    cases[f"plant step, 1 ms at {4 * subs} substeps"] = lambda: timed_calls(p_fine)
    cases["lockstep Figure 3 run (direct backend)"] = lambda: lockstep(base)
    report: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "runs": args.runs,
        "results": {},
    }
    for name, case in cases.items():
        print(f"... {name}", file=sys.stderr, flush=True)
        report["results"][name] = median_of([case() for _ in range(args.runs)])
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"CPython {report['python']} on {report['machine']}, median of {args.runs} runs\n")
    print("| measurement | p50 | p99 | max |")
    print("|---|---:|---:|---:|")
    for name, r in report["results"].items():
        if "p50_us" in r:
            p50, p99, top = r["p50_us"], r["p99_us"], r["max_us"]
            print(f"| {name} | {p50:.1f} µs | {p99:.1f} µs | {top:.0f} µs |")
    print()
    r = report["results"]["lockstep Figure 3 run (direct backend)"]
    lo, hi = r["spread"]["x_real_time"]
    print(
        f"lockstep: {r['cycle_us']:.1f} µs per 1 ms cycle = {r['x_real_time']:.1f}× real time "
        f"(runs {lo:.1f}–{hi:.1f}×)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
