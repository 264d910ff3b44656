"""Load benchmark: clients polling ``status`` against ``dmcd run``, and what it costs the cycle.

Starts the daemon on the embedded default (two simulated EPOS3 drives on a virtual bus,
in real time) as a subprocess, twice: idle for ``--seconds``, then with ``--clients``
clients (one connection each, asyncio in this process) polling ``status`` at ``--rate``
Hz each for as long. For each run it reports the cycle's start jitter p50/p99/p99.9/max
and compute p99 (``status.cycle``, over the run since start-up: a fresh daemon each time),
the overruns, skipped deadlines and the share of deadlines kept over the measured window
(counter deltas), and for the load run the request rate achieved, the response latency
percentiles (from writing a request to reading its answer) and whether every request got
exactly one answer, in order, on its connection ("nothing acknowledged is lost").

With ``--subscribers N`` a third run has N connections subscribed to telemetry at
``--sub-rate`` Hz each (default 1000, the most ``subscribe`` allows), each with a field list
of its own (so that no two share an encoded line), and reports the notifications each got
per second and how many the daemon's telemetry budget put off to a later cycle.

Then (unless ``--no-profile``) it times, in this process (the daemon stepped in lockstep),
what one ``status`` costs inside the daemon: parsing the line, the result (built once per
cycle), encoding it, and the cycle statistics' percentiles ``status`` refreshes every 0.5 s.

    python bench/bench_load.py [--seconds 30] [--clients 50] [--rate 100]
                               [--subscribers 64 [--sub-rate 1000]] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import timeit
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_realtime import rpc

WARM_UP_S = 1.0
REQUEST = b'{"jsonrpc":"2.0","id":%d,"method":"status"}\n'


# -- the daemon -----------------------------------------------------------------------------


class DaemonProcess:
    """``dmcd run`` on a temporary socket (and state directory), stopped on exit."""

    def __init__(self) -> None:
        self.tmp = tempfile.TemporaryDirectory()
        self.path = Path(self.tmp.name) / "dmcd.sock"
        state = str(Path(self.tmp.name) / "state")
        env = {**os.environ, "STATE_DIRECTORY": state, "XDG_STATE_HOME": state}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(self.path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
        )  # fmt: skip

    def __enter__(self) -> DaemonProcess:
        deadline = time.monotonic() + 30
        while not self.path.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError("dmcd run did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        self.tmp.cleanup()

    def status(self) -> dict[str, Any]:
        result: dict[str, Any] = rpc(self.path, "status")["result"]
        return result


# -- the load -------------------------------------------------------------------------------


@dataclass
class ClientResult:
    sent: int = 0
    answered: int = 0  # answers with the id of the request just sent, each once
    wrong: int = 0  # answers out of order, duplicated, or errors
    extra: int = 0  # lines after the last answer (there must be none)
    latencies_s: list[float] = field(default_factory=list)


@dataclass
class LoadResult:
    clients: int
    seconds: float
    rate_hz: float
    sent: int
    answered: int
    wrong: int
    extra: int
    failed_clients: int
    requests_per_s: float
    latency_p50_ms: float
    latency_p99_ms: float
    latency_p999_ms: float
    latency_max_ms: float

    @property
    def nothing_lost(self) -> bool:
        return (
            self.sent == self.answered and not self.wrong and not self.extra
            and not self.failed_clients
        )  # fmt: skip


async def _client(path: Path, index: int, clients: int, seconds: float, rate: float,
                  t0: float, out: ClientResult) -> None:  # fmt: skip
    loop = asyncio.get_running_loop()
    reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)
    try:
        period = 1.0 / rate
        next_t = t0 + period * index / clients  # independent pollers: spread over a period
        end = t0 + seconds
        while next_t < end:
            delay = next_t - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            out.sent += 1
            rid = out.sent
            started = time.perf_counter()
            writer.write(REQUEST % rid)
            line = await asyncio.wait_for(reader.readline(), 10.0)
            out.latencies_s.append(time.perf_counter() - started)
            doc = json.loads(line) if line else {}
            if doc.get("id") == rid and "result" in doc:
                out.answered += 1
            else:
                out.wrong += 1
            next_t = max(next_t + period, loop.time())  # a late poll is not made up for
        # nothing may follow the last answer: the next line answers a last request
        writer.write(b'{"jsonrpc":"2.0","id":"last","method":"stop"}\n')
        while True:
            doc = json.loads(await asyncio.wait_for(reader.readline(), 10.0))
            if doc.get("id") == "last":
                break
            out.extra += 1
    finally:
        writer.close()
        await writer.wait_closed()


async def _load(
    path: Path, seconds: float, clients: int, rate: float
) -> list[tuple[ClientResult, Any]]:
    loop = asyncio.get_running_loop()
    t0 = loop.time() + 0.2
    results = [ClientResult() for _ in range(clients)]
    outcomes = await asyncio.gather(
        *(_client(path, i, clients, seconds, rate, t0, r) for i, r in enumerate(results)),
        return_exceptions=True,
    )
    return list(zip(results, outcomes, strict=True))


def load(path: Path, seconds: float, clients: int, rate: float) -> LoadResult:
    """``clients`` connections each polling ``status`` at ``rate`` Hz for ``seconds``."""
    pairs = asyncio.run(_load(path, seconds, clients, rate))
    lat: list[float] = sorted(x for r, _ in pairs for x in r.latencies_s) or [0.0]

    def q(p: float) -> float:
        return 1e3 * lat[min(len(lat) - 1, int(p * len(lat)))]

    answered = sum(r.answered for r, _ in pairs)
    return LoadResult(
        clients=clients, seconds=seconds, rate_hz=rate,
        sent=sum(r.sent for r, _ in pairs), answered=answered,
        wrong=sum(r.wrong for r, _ in pairs), extra=sum(r.extra for r, _ in pairs),
        failed_clients=sum(isinstance(o, BaseException) for _, o in pairs),
        requests_per_s=answered / seconds,
        latency_p50_ms=q(0.5), latency_p99_ms=q(0.99), latency_p999_ms=q(0.999),
        latency_max_ms=1e3 * lat[-1],
    )  # fmt: skip


# -- the subscribers ------------------------------------------------------------------------


async def _subscriber(path: Path, fields: tuple[str, ...], rate: float, seconds: float) -> int:
    """Subscribe, then count the telemetry lines read in ``seconds``."""
    reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)
    try:
        params = {"fields": list(fields), "rate_hz": rate}
        writer.write(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "subscribe",
                                 "params": params}).encode() + b"\n")  # fmt: skip
        count = 0
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while (left := end - loop.time()) > 0:
            try:
                line = await asyncio.wait_for(reader.readline(), left)
            except TimeoutError:
                break
            if not line:
                raise ConnectionError("the daemon closed the connection")
            count += b'"telemetry"' in line
        return count
    finally:
        writer.close()
        await writer.wait_closed()


def subscribe(
    path: Path, seconds: float, subscribers: int, rate: float, same: bool = False
) -> dict[str, Any]:
    """``subscribers`` connections at ``rate`` Hz, each a field list of its own (``same``:
    all with every field, so that they share one encoded line and cost only its sends)."""
    from dmcd.server.protocol import TELEMETRY_FIELDS

    if same:
        lists = [tuple(TELEMETRY_FIELDS)] * subscribers
    else:
        lists = list(itertools.islice(itertools.permutations(TELEMETRY_FIELDS), subscribers))

    async def all_of() -> list[int | BaseException]:
        return await asyncio.gather(
            *(_subscriber(path, f, rate, seconds) for f in lists), return_exceptions=True
        )

    outcomes = asyncio.run(all_of())
    counts = [c for c in outcomes if isinstance(c, int)]
    per_s = sorted(c / seconds for c in counts) or [0.0]
    return {
        "subscribers": subscribers, "rate_hz": rate, "same_fields": same,
        "failed": len(outcomes) - len(counts),
        "notifications": sum(counts), "per_client_min_hz": per_s[0],
        "per_client_median_hz": per_s[len(per_s) // 2], "per_client_max_hz": per_s[-1],
    }  # fmt: skip


# -- a run ----------------------------------------------------------------------------------


def run(
    seconds: float,
    clients: int,
    rate: float,
    subscribers: int = 0,
    sub_rate: float = 1e3,
    same: bool = False,
) -> dict[str, Any]:
    """A fresh daemon, idle (``clients`` and ``subscribers`` 0) or loaded, for ``seconds``."""
    with DaemonProcess() as daemon:
        time.sleep(WARM_UP_S)
        before = daemon.status()["cycle"]
        loaded = load(daemon.path, seconds, clients, rate) if clients else None
        subs = subscribe(daemon.path, seconds, subscribers, sub_rate, same) if subscribers else None
        if loaded is None and subs is None:
            time.sleep(seconds)
        after = daemon.status()["cycle"]
        time.sleep(0.6)  # status caches its percentiles for 0.5 s: a fresh set
        final = daemon.status()
    cycles = after["cycles"] - before["cycles"]
    skipped = after["skipped"] - before["skipped"]
    cycle = final["cycle"]
    out: dict[str, Any] = {
        "seconds": seconds, "clients": clients, "rate_hz": rate, "cycles": cycles,
        "overruns": after["overruns"] - before["overruns"], "skipped": skipped,
        "on_time": cycles / (cycles + skipped) if cycles else 0.0,
        "window_cycles": cycle["window"], "state": final["state"],
        **{k[:-3] + "_us": cycle[k] / 1e3 for k in cycle if k.endswith("_ns")},
    }  # fmt: skip
    if loaded is not None:
        out["load"] = {**asdict(loaded), "nothing_lost": loaded.nothing_lost}
    if subs is not None:
        server = final.get("server", {})
        out["subscribe"] = {**subs, "telemetry_deferred": server.get("telemetry_deferred")}
    return out


# -- what one status costs, in this process -------------------------------------------------


def profile(requests_per_s: float) -> dict[str, float]:
    """µs per ``status`` request inside the daemon, stepped in lockstep in this process."""
    from dmcd.config import apply_overrides
    from dmcd.runtime.backends import open_backend
    from dmcd.runtime.clock import CycleStats, LockstepClock
    from dmcd.schema import Config
    from dmcd.server import protocol
    from dmcd.server.daemon import Daemon

    with tempfile.TemporaryDirectory() as tmp:
        config = apply_overrides(
            Config(), ["daemon.fifo_priority=0", f"daemon.state_dir={tmp}/state"]
        )
        daemon = Daemon(config, f"{tmp}/dmcd.sock")
        daemon.backend = open_backend(config, 0.0)
        try:
            clock = LockstepClock(config.period_s)
            daemon.build(clock)
            clock.start()
            for _ in range(2000):
                daemon.step(clock.wait_next(), time.monotonic_ns() + 300_000)
            line = REQUEST.rstrip(b"\n") % 1
            request = protocol.parse_line(line)
            assert isinstance(request, protocol.Request)
            daemon._status()  # the percentiles cached: the per-call cost

            def each(fn: Any, n: int = 2000) -> float:
                return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6

            result = daemon._status()  # the dict: dispatch answers it encoded (Encoded)
            build = getattr(daemon, "_build_status", daemon._status)  # once per cycle
            encoded = protocol.Encoded.of(result)
            out = {
                "parse_us": each(lambda: protocol.parse_line(line)),
                "build_us": each(build),
                "dispatch_us": each(lambda: daemon.dispatch(None, request)),  # type: ignore[arg-type]
                "encode_us": each(lambda: protocol.response(1, result)),
                "splice_us": each(lambda: protocol.response(1, encoded)),
                "bytes": float(len(protocol.response(1, result))),
            }
            out["request_us"] = out["parse_us"] + out["dispatch_us"] + out["encode_us"]
            out["shared_us"] = out["parse_us"] + out["dispatch_us"] + out["splice_us"]
            stats = CycleStats()
            for fill in (2_000, 30_000, stats.size):
                while stats.cycles < fill:
                    stats.record(50_000 + stats.cycles % 97 * 1000, 150_000, 0)
                out[f"summary_{fill}_us"] = each(stats.summary, 5)
            out["load_ms_per_s"] = requests_per_s * out["request_us"] / 1e3
            return out
        finally:
            daemon.server.close()
            daemon.backend.close()


# -- the report -----------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="each run, s (30)")
    parser.add_argument("--clients", type=int, default=50, help="connections (50)")
    parser.add_argument("--rate", type=float, default=100.0, help="polls/s per client (100)")
    parser.add_argument(
        "--subscribers",
        type=int,
        default=0,
        help="a third run: this many telemetry subscribers (0: none)",
    )
    parser.add_argument("--sub-rate", type=float, default=1e3, help="their rate, Hz (1000)")
    parser.add_argument(
        "--same-fields",
        action="store_true",
        help="the subscribers all ask for every field (one shared line)",
    )
    parser.add_argument("--no-idle", action="store_true", help="skip the idle run")
    parser.add_argument("--no-profile", action="store_true", help="skip the status profile")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = [] if args.no_idle else [run(args.seconds, 0, args.rate)]
    results.append(run(args.seconds, args.clients, args.rate))
    if args.subscribers:
        results.append(
            run(args.seconds, 0, args.rate, args.subscribers, args.sub_rate, args.same_fields)
        )
    loaded = next(r for r in results if "load" in r)
    prof = None if args.no_profile else profile(args.clients * args.rate)
    if args.json:
        print(json.dumps({"runs": results, "status_profile": prof}, indent=2))
        return 0 if loaded["load"]["nothing_lost"] else 1
    print(
        "| run | cycles | jitter p50 | p99 | p99.9 | max | compute p99 | overruns | skipped "
        "| on time | requests/s | latency p50 | p99 | p99.9 | max | every request answered once |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in results:
        ld = r.get("load")
        sub = r.get("subscribe")
        name = f"{r['clients']} clients x {r['rate_hz']:g} Hz" if ld else "idle"
        if sub:
            name = f"{sub['subscribers']} subscribers x {sub['rate_hz']:g} Hz"
        tail = (
            f"| {ld['requests_per_s']:.0f} | {ld['latency_p50_ms']:.2f} ms "
            f"| {ld['latency_p99_ms']:.2f} ms | {ld['latency_p999_ms']:.2f} ms "
            f"| {ld['latency_max_ms']:.2f} ms | {'yes' if ld['nothing_lost'] else 'NO'} "
            f"({ld['answered']}/{ld['sent']}, {ld['wrong']} wrong, {ld['extra']} extra) |"
            if ld
            else "| - | - | - | - | - | - |"
        )
        print(
            f"| {name} | {r['cycles']} | {r['jitter_p50_us']:.0f} µs | {r['jitter_p99_us']:.0f} µs "
            f"| {r['jitter_p999_us']:.0f} µs | {r['jitter_max_us']:.0f} µs "
            f"| {r['compute_p99_us']:.0f} µs | {r['overruns']} | {r['skipped']} "
            f"| {100 * r['on_time']:.2f} % " + tail
        )
    if prof is not None:
        print(
            f"\none status inside the daemon (lockstep, this process): parse "
            f"{prof['parse_us']:.1f} µs + result {prof['dispatch_us']:.1f} µs (built "
            f"{prof['build_us']:.1f} µs once per cycle) + encode {prof['encode_us']:.1f} µs = "
            f"{prof['request_us']:.1f} µs ({prof['bytes']:.0f} bytes); at "
            f"{args.clients * args.rate:.0f}/s: {prof['load_ms_per_s']:.0f} ms of the cycle "
            f"thread per second. Encoded once per cycle (protocol.Encoded) a request would "
            f"cost {prof['shared_us']:.1f} µs. Percentiles refreshed every 0.5 s: "
            f"{prof['summary_2000_us']:.0f} µs (2 000 cycles held), "
            f"{prof['summary_30000_us']:.0f} µs (30 000), "
            f"{prof['summary_65536_us']:.0f} µs (65 536, the ring full after 65 s)"
        )
    for r in results:
        if sub := r.get("subscribe"):
            print(
                f"\n{sub['subscribers']} subscribers at {sub['rate_hz']:g} Hz, "
                f"{'all the same fields' if sub['same_fields'] else 'each a field list of its own'}"
                f": {sub['notifications']} notifications in {r['seconds']:g} s, per "
                f"client {sub['per_client_min_hz']:.0f}/{sub['per_client_median_hz']:.0f}/"
                f"{sub['per_client_max_hz']:.0f} Hz (min/median/max), "
                f"{sub['telemetry_deferred']} put off by the budget, {sub['failed']} failed"
            )
    return 0 if loaded["load"]["nothing_lost"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
