"""Benchmark: deadline misses while retargeting at 10 Hz, against idle, in the same run.

Starts ``dmcd run`` on the embedded default (two simulated EPOS3 drives on a virtual bus,
in real time, 1 kHz) as a subprocess. Per run, two phases of ``--seconds`` each, with the
same client load (a 1 kHz telemetry subscriber with ``cycle``, ``jitter_us`` and
``compute_us``, and a ``status`` poll at 10 Hz):

* idle: the cart holds;
* retarget: 100 ``move`` requests at 10 Hz to seeded random targets in [0.01, 0.09] m,
  every one a retarget of the running motion (checked: ``"retargeted": true``).

For each phase: deadlines skipped and overruns (the status counters' difference), and
from the telemetry the per-cycle start jitter and compute time (p50, p99, max); for the
retargets what each cost the cycle's thread (status ``server.plan_last_us``: predicting
the state and handing it over, or switching to the plan the planner process sent back),
and how many went to that process and how many had to be planned again because the
answer came after the cycle it was planned for (``server.plans_offloaded``,
``server.plan_reissues``). Whatever runs between cycles shows in the jitter and the
deadline misses, not in the compute time.

    python bench/bench_retarget.py [--runs 3] [--seconds 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench_soak import Rpc  # bench/ is the script's own directory


class Subscriber:
    def __init__(self, path: Path) -> None:
        self.rpc = Rpc(path, timeout_s=30.0)
        self.rows: list[tuple[int, float, float]] = []
        self.rpc.call("subscribe", fields=["cycle", "jitter_us", "compute_us"], rate_hz=1000)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while True:
            try:
                line = self.rpc.file.readline()
            except (OSError, ValueError):
                return
            if not line:
                return
            doc = json.loads(line)
            if doc.get("method") == "telemetry":
                p = doc["params"]
                self.rows.append((p["cycle"], p["jitter_us"], p["compute_us"]))

    def close(self) -> None:
        self.rpc.sock.close()
        self.thread.join(timeout=5)


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def phase(rpc: Rpc, sub: Subscriber, seconds: float, targets: list[float] | None) -> dict[str, Any]:
    before = rpc.call("status")["result"]
    k0 = len(sub.rows)
    plans: list[float] = []
    retargeted = 0
    start = time.monotonic()
    ticks = round(seconds * 10)
    for i in range(ticks):
        if targets is not None and i < len(targets):
            result = rpc.call("move", position=targets[i])["result"]
            retargeted += bool(result.get("retargeted"))
            plans.append(rpc.call("status")["result"]["server"]["plan_last_us"])
        else:
            rpc.call("status")
        time.sleep(max(0.0, start + (i + 1) * 0.1 - time.monotonic()))
    after = rpc.call("status")["result"]
    rows = sub.rows[k0:]
    jitter = [r[1] for r in rows]
    compute = [r[2] for r in rows]
    b, a = before["cycle"], after["cycle"]
    return {
        "cycles": a["cycles"] - b["cycles"],
        "skipped": a["skipped"] - b["skipped"],
        "overruns": a["overruns"] - b["overruns"],
        "samples": len(rows),
        "jitter_p50_us": pct(jitter, 0.5), "jitter_p99_us": pct(jitter, 0.99),
        "jitter_max_us": max(jitter, default=float("nan")),
        "compute_p50_us": pct(compute, 0.5), "compute_p99_us": pct(compute, 0.99),
        "compute_max_us": max(compute, default=float("nan")),
        "retargets": len(plans), "retargeted": retargeted,
        "plan_p50_us": pct(plans, 0.5), "plan_p99_us": pct(plans, 0.99),
        "plan_max_us": max(plans, default=float("nan")),
        "offloaded": after["server"]["plans_offloaded"] - before["server"]["plans_offloaded"],
        "reissues": after["server"]["plan_reissues"] - before["server"]["plan_reissues"],
        "faults": after["fault"],
    }  # fmt: skip


def run(seconds: float, seed: int) -> dict[str, Any]:
    rng = random.Random(seed)
    targets = [round(rng.uniform(0.01, 0.09), 6) for _ in range(100)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dmcd.sock"
        proc = subprocess.Popen([sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        try:
            deadline = time.monotonic() + 30
            while not path.exists():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("dmcd run did not start")
                time.sleep(0.05)
            rpc = Rpc(path, timeout_s=30.0)
            rpc.call("move", position=0.05)
            rpc.call("wait", until="settled", timeout=30)
            sub = Subscriber(path)
            time.sleep(0.5)
            idle = phase(rpc, sub, seconds, None)
            rpc.call("move", position=0.02)
            time.sleep(0.3)
            busy = phase(rpc, sub, max(seconds, 10.0), targets)
            sub.close()
            rpc.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    return {"idle": idle, "retarget": busy}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = [run(args.seconds, seed) for seed in range(args.runs)]
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(
        "| run | phase | cycles | skipped | overruns | jitter p50/p99/max µs "
        "| compute p50/p99/max µs | retargets | cost p50/p99/max µs | offloaded | reissued |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for i, r in enumerate(results):
        for name in ("idle", "retarget"):
            p = r[name]
            plan = (f"{p['plan_p50_us']:.0f} / {p['plan_p99_us']:.0f} / {p['plan_max_us']:.0f}"
                    if p["retargets"] else "-")  # fmt: skip
            print(f"| {i} | {name} | {p['cycles']} | {p['skipped']} | {p['overruns']} "
                  f"| {p['jitter_p50_us']:.0f} / {p['jitter_p99_us']:.0f} / "
                  f"{p['jitter_max_us']:.0f} | {p['compute_p50_us']:.0f} / "
                  f"{p['compute_p99_us']:.0f} / {p['compute_max_us']:.0f} "
                  f"| {p['retargeted']}/{p['retargets']} | {plan} "
                  f"| {p['offloaded']} | {p['reissues']} |")  # fmt: skip
    for name in ("idle", "retarget"):
        skipped = [r[name]["skipped"] for r in results]
        print(f"{name}: skipped deadlines per run {skipped}, median {statistics.median(skipped)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
