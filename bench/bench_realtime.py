"""Benchmark of the real-time cycle: ``dmcd run`` for N seconds at 1 kHz, jitter and overruns.

Starts the daemon on the embedded default (two simulated EPOS3 drives on a virtual bus,
in the same process, in real time) as a subprocess, lets it hold for ``--seconds``, and
reads the cycle statistics from ``status``: start jitter p50/p99/p99.9/max, compute time,
overruns and the share of cycles on time. With ``--clients`` a second run adds a client
subscribed to telemetry at 100 Hz and one commanding moves, to compare the percentiles.

    python bench/bench_realtime.py [--seconds 60] [--clients] [--json]
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any


def rpc(path: Path, method: str, **params: Any) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10.0)
        s.connect(str(path))
        s.sendall(json.dumps({"jsonrpc": "2.0", "id": 1, "method": method,
                              "params": params}).encode() + b"\n")  # fmt: skip
        f = s.makefile("rb")
        while True:
            doc = json.loads(f.readline())
            if doc.get("id") == 1:
                return doc  # type: ignore[no-any-return]


def load(path: Path, stop: threading.Event) -> int:
    """A 100 Hz subscriber and a commander moving back and forth; returns notifications."""
    sub = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sub.settimeout(5.0)
    sub.connect(str(path))
    sub.sendall(b'{"jsonrpc":"2.0","id":1,"method":"subscribe","params":{"rate_hz":100}}\n')
    count = 0
    reader = sub.makefile("rb")

    def commander() -> None:
        target = 0.001
        while not stop.is_set():
            rpc(path, "move", position=target)
            rpc(path, "wait", until="idle", timeout=30)
            target = 0.0 if target else 0.001

    thread = threading.Thread(target=commander, daemon=True)
    thread.start()
    while not stop.is_set():
        if reader.readline():
            count += 1
    sub.close()
    return count


def run(seconds: float, clients: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dmcd.sock"
        proc = subprocess.Popen([sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
        try:
            deadline = time.monotonic() + 30
            while not path.exists():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("dmcd run did not start")
                time.sleep(0.05)
            stop = threading.Event()
            notes: list[int] = []
            worker = None
            if clients:
                worker = threading.Thread(target=lambda: notes.append(load(path, stop)))
                worker.start()
            time.sleep(seconds)
            stop.set()
            if worker is not None:
                worker.join(timeout=35)
            status = rpc(path, "status")["result"]
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
            if proc.stderr is not None:
                proc.stderr.close()
    cycle = status["cycle"]
    cycles = cycle["cycles"]
    return {
        "seconds": seconds, "clients": clients, "cycles": cycles,
        "overruns": cycle["overruns"], "skipped": cycle["skipped"],
        "on_time": 1.0 - cycle["missed_ratio"], "notifications": notes[0] if notes else 0,
        **{k[:-3] + "_us": cycle[k] / 1e3 for k in cycle if k.endswith("_ns")},
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--clients", action="store_true", help="also a run with two clients")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = [run(args.seconds, False)]
    if args.clients:
        results.append(run(args.seconds, True))
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print("| run | cycles | jitter p50 | p99 | p99.9 | max | compute p99 | overruns | on time |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        name = "two clients" if r["clients"] else "idle"
        print(
            f"| {name} | {r['cycles']} | {r['jitter_p50_us']:.0f} µs | {r['jitter_p99_us']:.0f} µs "
            f"| {r['jitter_p999_us']:.0f} µs | {r['jitter_max_us']:.0f} µs "
            f"| {r['compute_p99_us']:.0f} µs | {r['overruns']} | {100 * r['on_time']:.2f} % |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
