"""Soak: ``dmcd run`` (embedded default) under moves every second and 100 Hz status polls.

Measures the daemon's resident memory (VmRSS from /proc/PID/status, once a second) and
reports its growth after the warm-up; the claim is ≤ 1 MiB over 10 minutes. Also: the
status round trip (median/p99), the moves' answers, the cycle's jitter and skipped
deadlines, the collector's figures and the log queue's, from the daemon's ``status``.

    PYTHONPATH=$PWD python bench/bench_soak.py                 # 10 minutes
    PYTHONPATH=$PWD python bench/bench_soak.py --seconds 60    # a short check

Exit status 1 when the growth is over the limit (or the daemon faulted or died).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


class Rpc:
    def __init__(self, path: Path, timeout_s: float = 10.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        self.sock.connect(str(path))
        self.file = self.sock.makefile("rwb")
        self.next_id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        line = {"jsonrpc": "2.0", "id": self.next_id, "method": method, "params": params}
        self.file.write(json.dumps(line).encode() + b"\n")
        self.file.flush()
        while True:
            doc: dict[str, Any] = json.loads(self.file.readline())
            if doc.get("id") == self.next_id:
                return doc

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="soak length (s)")
    ap.add_argument(
        "--warmup",
        type=float,
        default=None,
        help="seconds before the baseline (default: 10%% of the run, ≥ 20 s)",
    )
    ap.add_argument("--poll-hz", type=float, default=100.0)
    ap.add_argument("--move-every", type=float, default=1.0, help="seconds between moves")
    ap.add_argument(
        "--step", type=float, default=0.0002, help="move length (m): 0.94 s with the default limits"
    )
    ap.add_argument("--limit-mib", type=float, default=1.0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    warmup = args.warmup if args.warmup is not None else max(20.0, 0.1 * args.seconds)
    tmp = Path(tempfile.mkdtemp(prefix="dmcd-soak-"))
    sock = tmp / "dmcd.sock"
    sets = [a for kv in args.overrides for a in ("--set", kv)]
    with (tmp / "stderr").open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(sock),
             "--set", f"daemon.state_dir={tmp / 'state'}", *sets],
            stdout=subprocess.DEVNULL, stderr=err, env={**os.environ},
        )  # fmt: skip
    rpc: Rpc | None = None
    status_rtt: list[float] = []
    move_rtt: list[float] = []
    busy = faulted = 0
    rss: list[tuple[float, int]] = []
    try:
        end = time.monotonic() + 30.0
        while not sock.exists():
            if proc.poll() is not None or time.monotonic() > end:
                print((tmp / "stderr").read_text(), file=sys.stderr)
                return 1
            time.sleep(0.05)
        rpc = Rpc(sock)
        home = rpc.call("status")["result"]["target"]
        start = time.monotonic()
        next_poll = next_move = next_rss = start
        away = True  # moves alternate between home + step and home
        while (now := time.monotonic()) - start < args.seconds:
            if now >= next_rss:
                rss.append((now - start, rss_kib(proc.pid)))
                next_rss += 1.0
            if now >= next_move:
                t0 = time.perf_counter()
                doc = rpc.call("move", position=home + args.step if away else home)
                move_rtt.append(time.perf_counter() - t0)
                if "error" in doc:
                    busy += doc["error"]["code"] == -32002
                    faulted += doc["error"]["code"] == -32003
                away = not away
                next_move += args.move_every
            if now >= next_poll:
                t0 = time.perf_counter()
                rpc.call("status")
                status_rtt.append(time.perf_counter() - t0)
                next_poll += 1.0 / args.poll_hz
            time.sleep(max(0.0, min(next_poll, next_move, next_rss) - time.monotonic()))
        final = rpc.call("status")["result"]
    finally:
        if rpc is not None:
            rpc.close()
        alive = proc.poll() is None
        proc.terminate()
        proc.wait(timeout=20)
    base = [kib for t, kib in rss if t >= warmup]
    growth_kib = base[-1] - base[0] if base else 0
    peak_kib = max(base) - base[0] if base else 0
    cyc = final["cycle"]
    report = {
        "seconds": args.seconds, "warmup_s": warmup,
        "rss_kib": {"start": rss[0][1], "after_warmup": base[0] if base else None,
                    "end": rss[-1][1], "growth_after_warmup": growth_kib,
                    "peak_above_warmup": peak_kib},
        "status_rtt_ms": {"n": len(status_rtt), "median": 1e3 * statistics.median(status_rtt),
                          "p99": 1e3 * pct(status_rtt, 0.99), "max": 1e3 * max(status_rtt)},
        "move_rtt_ms": {"n": len(move_rtt), "median": 1e3 * statistics.median(move_rtt),
                        "p99": 1e3 * pct(move_rtt, 0.99), "busy": busy, "faulted": faulted},
        "cycle": {k: cyc.get(k) for k in ("cycles", "skipped", "overruns", "missed_ratio",
                                          "jitter_p50_ns", "jitter_p99_ns",
                                          "compute_p50_ns", "compute_p99_ns")},
        "gc": final.get("gc"), "log": final.get("log"), "state": final["state"],
        "fault": final["fault"], "daemon_alive": alive,
    }  # fmt: skip
    print(json.dumps(report, indent=1))
    ok = alive and final["state"] != "faulted" and growth_kib <= args.limit_mib * 1024
    print(f"RSS growth after {warmup:.0f} s warm-up: {growth_kib} KiB over "
          f"{args.seconds - warmup:.0f} s (limit {args.limit_mib * 1024:.0f} KiB): "
          f"{'PASS' if ok else 'FAIL'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
