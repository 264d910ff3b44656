"""Benchmark of the cycle over the CAN bus: frames per cycle, bus load, lockstep speed.

Runs the Figure 3 move on two simulated EPOS3 drives over a python-can virtual bus with
``--canlog``, reads the log back with ``can.LogReader`` and counts, per cycle of the
steady state (between the first and the last SYNC of the run), the SYNCs, each drive's
TPDO and RPDO, heartbeats, EMCY and any SDO; then the bus time that traffic takes at
1 Mbit/s (standard frames: 47 + 8·n bits, up to ⌊(34 + 8·n − 1)/4⌋ more with worst-case
bit stuffing). Also times lockstep runs over the bus against the direct backend
(median of ``--runs``).

    python bench/bench_bus.py [--runs 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout too

import can

from dmcd.config import apply_overrides
from dmcd.runtime.scenarios import FIG3
from dmcd.runtime.simulate import simulate
from dmcd.schema import Config

BITRATE = 1_000_000


def frame_bits(dlc: int) -> tuple[int, int]:
    """(bits without stuffing, worst case with stuffing) of a standard data frame."""
    plain = 47 + 8 * dlc
    return plain, plain + (34 + 8 * dlc - 1) // 4


def classify(cob: int, nodes: tuple[int, int], master: int) -> str:
    a, b = nodes
    names = {
        0x080: "SYNC", 0x180 + a: "TPDO a", 0x180 + b: "TPDO b", 0x200 + a: "RPDO a",
        0x200 + b: "RPDO b", 0x700 + a: "heartbeat a", 0x700 + b: "heartbeat b",
        0x700 + master: "heartbeat master", 0x080 + a: "EMCY a", 0x080 + b: "EMCY b",
    }  # fmt: skip
    if cob in names:
        return names[cob]
    if 0x580 <= cob <= 0x67F:
        return "SDO"
    return f"other 0x{cob:03X}"


def traffic(config: Config) -> dict[str, Any]:
    d = config.drives
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.log"
        result = simulate(config, FIG3[1], FIG3[0], canlog=str(path))
        messages = list(can.LogReader(str(path)))
    # the run's cycles: its SYNCs are the last `cycles` ones (set-up SDO and the CiA 402
    # enable cycles come before)
    sync_at = [i for i, m in enumerate(messages) if m.arbitration_id == 0x080]
    run_syncs = sync_at[-result.metrics["cycles"] - 1 : -1]  # close() sends one more
    steady = messages[run_syncs[0] : run_syncs[-1]]
    before = messages[: run_syncs[0]]
    cycles = sum(1 for m in steady if m.arbitration_id == 0x080)
    counts = Counter(classify(m.arbitration_id, d.node_ids, d.master_node_id) for m in steady)
    bits = sum(frame_bits(m.dlc)[0] for m in steady)
    worst = sum(frame_bits(m.dlc)[1] for m in steady)
    per_cycle_us = bits / cycles / BITRATE * 1e6
    worst_us = worst / cycles / BITRATE * 1e6
    return {
        "cycles": cycles,
        "run_cycles": result.metrics["cycles"],
        "frames_in_log": len(messages),
        "before_the_run": dict(
            Counter(classify(m.arbitration_id, d.node_ids, d.master_node_id) for m in before)
        ),
        "per_cycle": {k: v / cycles for k, v in sorted(counts.items())},
        "bus_time_per_cycle_us": per_cycle_us,
        "bus_time_per_cycle_worst_us": worst_us,
        "bus_load": per_cycle_us * 1e-6 / config.period_s,
        "bus_load_worst": worst_us * 1e-6 / config.period_s,
    }


def speed(config: Config) -> float:
    start = time.perf_counter()
    result = simulate(config, FIG3[1], FIG3[0])
    return float(result.metrics["simulated_s"] / (time.perf_counter() - start))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="timed runs per backend (median)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    config = Config()
    print("... counting the traffic of a Figure 3 run", file=sys.stderr, flush=True)
    report: dict[str, Any] = {"traffic": traffic(config)}
    for bus in ("virtual", "direct"):
        print(f"... timing {args.runs} lockstep runs on {bus}", file=sys.stderr, flush=True)
        cfg = apply_overrides(config, [f"drives.bus={bus}"])
        runs = [speed(cfg) for _ in range(args.runs)]
        report[f"x_real_time_{bus}"] = {
            "median": statistics.median(runs), "min": min(runs), "max": max(runs),
        }  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    t = report["traffic"]
    print(f"steady state over {t['cycles']} cycles (log of {t['frames_in_log']} frames):\n")
    print(f"before the run (set-up and enabling): {t['before_the_run']}\n")
    print("| frame | per cycle |")
    print("|---|---:|")
    for name, n in t["per_cycle"].items():
        print(f"| {name} | {n:.4f} |")
    print(
        f"\nbus time per 1 ms cycle at 1 Mbit/s: {t['bus_time_per_cycle_us']:.0f} µs "
        f"({100 * t['bus_load']:.1f} % load), worst-case stuffing "
        f"{t['bus_time_per_cycle_worst_us']:.0f} µs ({100 * t['bus_load_worst']:.1f} %)"
    )
    for bus in ("virtual", "direct"):
        r = report[f"x_real_time_{bus}"]
        print(
            f"lockstep {bus}: {r['median']:.1f}× real time "
            f"(median of {args.runs}; {r['min']:.1f}–{r['max']:.1f}×)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
