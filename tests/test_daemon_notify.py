"""sd_notify end to end: ``dmcd run`` as a real subprocess, with this test as systemd.

systemd's side of ``Type=notify`` is played by an AF_UNIX datagram socket bound in the
test's directory: the daemon gets ``NOTIFY_SOCKET`` (and ``WATCHDOG_USEC``) in its
environment and ``WATCHDOG_PID`` set to its own pid the way systemd does it, between
fork and exec (here ``sh -c 'WATCHDOG_PID=$$ exec …'``). Every datagram is read as it
comes, stamped on arrival, with the sender's pid from SCM_CREDENTIALS: what systemd
checks for ``NotifyAccess=main``. The unit tests of ``Notifier`` itself are in
``test_clock.py``; these check what the real daemon sends, and when.
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.test_daemon import Rpc

pytestmark = pytest.mark.skipif(
    not hasattr(socket, "SO_PASSCRED"), reason="SCM_CREDENTIALS is Linux-only"
)

WATCHDOG_USEC = 200_000
WATCHDOG_S = WATCHDOG_USEC / 1e6
"""systemd's WatchdogSec: the daemon should ping every half of it; a gap above all of it
is what systemd would kill the service for (the slack a noisy 2-core VM needs)."""

UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid
KEYS = {"READY", "STATUS", "WATCHDOG", "STOPPING"}


@dataclass(frozen=True)
class Datagram:
    t: float  # time.monotonic() when it was read
    pid: int  # the sender's, from SCM_CREDENTIALS
    lines: tuple[str, ...]

    def value(self, key: str) -> str | None:
        for line in self.lines:
            k, _, v = line.partition("=")
            if k == key:
                return v
        return None


class NotifySocket:
    """systemd's notify socket: a datagram socket read by a thread, every datagram kept."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.settimeout(0.05)
        self.created = time.monotonic()
        self.datagrams: list[Datagram] = []
        self.cond = threading.Condition()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._read, name="notify-socket", daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while not self.done.is_set():
            try:
                data, ancillary, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(UCRED.size))
            except TimeoutError:
                continue
            except OSError:
                return
            t = time.monotonic()
            pid = -1
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = UCRED.unpack_from(payload)[0]
            lines = tuple(data.decode("utf-8", errors="replace").split("\n"))
            with self.cond:
                self.datagrams.append(Datagram(t, pid, lines))
                self.cond.notify_all()

    def snapshot(self) -> list[Datagram]:
        with self.cond:
            return list(self.datagrams)

    def wait_for(
        self,
        line: str,
        timeout_s: float,
        after: float = -1.0,
        alive: Callable[[], bool] = lambda: True,
        log: Callable[[], str] = lambda: "",
    ) -> Datagram:
        """The first datagram read after ``after`` that has ``line``; bounded."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for d in self.datagrams:
                    if d.t > after and line in d.lines:
                        return d
                remaining = deadline - time.monotonic()
                assert remaining > 0, f"no {line} within {timeout_s} s: {self._summary()}"
                assert alive(), f"the daemon exited before {line}: {self._summary()}\n{log()}"
                self.cond.wait(min(remaining, 0.1))

    def watchdog_times(self, after: float) -> list[float]:
        return [d.t for d in self.snapshot() if d.t > after and "WATCHDOG=1" in d.lines]

    def _summary(self) -> str:
        kinds = [d.lines for d in self.datagrams if d.lines != ("WATCHDOG=1",)]
        pings = sum(d.lines == ("WATCHDOG=1",) for d in self.datagrams)
        return f"{pings} WATCHDOG=1 and {kinds}"

    def close(self) -> None:
        self.done.set()
        self.thread.join(timeout=5.0)
        self.sock.close()


@dataclass
class Service:
    proc: subprocess.Popen[bytes]
    notify: NotifySocket
    socket_path: Path
    log_path: Path
    ready: Datagram | None = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_ready(self) -> Datagram:
        self.ready = self.notify.wait_for("READY=1", 30.0, alive=self.alive, log=self.log)
        return self.ready


Start = Callable[..., Service]


@pytest.fixture
def start(tmp_path: Path) -> Iterator[Start]:
    """Start ``dmcd run`` under this test's "systemd"; every one is killed at teardown."""
    started: list[Service] = []

    def start_service(
        *args: str, watchdog_pid: str = "$$", watchdog_usec: int = WATCHDOG_USEC
    ) -> Service:
        home = tmp_path / f"s{len(started)}"
        home.mkdir()
        notify = NotifySocket(home / "notify")
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "NOTIFY_SOCKET": str(notify.path),
               "WATCHDOG_USEC": str(watchdog_usec)}  # fmt: skip
        env.pop("WATCHDOG_PID", None)
        socket_path = home / "dmcd.sock"
        log_path = home / "daemon.log"
        # systemd sets WATCHDOG_PID to the service's pid after fork, before exec: so does
        # this shell, whose pid (``$$``) exec hands on to the daemon
        command = [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(socket_path), *args]
        with log_path.open("wb") as log:  # a file, not a pipe nobody reads: never full
            proc = subprocess.Popen(
                ["/bin/sh", "-c", f'WATCHDOG_PID={watchdog_pid} exec "$@"', "sh", *command],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
            )  # fmt: skip
        service = Service(proc, notify, socket_path, log_path)
        started.append(service)
        return service

    try:
        yield start_service
    finally:
        for service in started:
            try:
                if service.proc.poll() is None:
                    service.proc.kill()
                service.proc.wait(timeout=10)
            finally:
                service.notify.close()


def _call(service: Service, method: str, **params: object) -> dict[str, object]:
    rpc = Rpc(service.socket_path, timeout_s=5.0)
    try:
        doc = rpc.call(method, **params)
    finally:
        rpc.close()
    assert "result" in doc, doc
    result = doc["result"]
    assert isinstance(result, dict)
    return result


def _stop(service: Service) -> Datagram:
    """SIGTERM as ``systemctl stop`` sends it: STOPPING=1, then exit 0."""
    sent = time.monotonic()
    service.proc.send_signal(signal.SIGTERM)
    stopping = service.notify.wait_for("STOPPING=1", 15.0, after=sent)
    assert service.proc.wait(timeout=15) == 0, service.log()
    return stopping


def _gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in itertools.pairwise(times)]


def test_ready_comes_once_the_drives_are_enabled_and_holding(start: Start) -> None:
    service = start()
    ready = service.wait_ready()
    status = _call(service, "status")  # at once: the daemon has run only a few cycles
    assert status["state"] == "holding", status
    drives = status["drives"]
    assert isinstance(drives, list)
    assert [d["state"] for d in drives] == ["OPERATION_ENABLED"] * 2
    assert status["fault"] is None
    # the cycle clock starts after READY=1: a small t means the drives were enabled when
    # READY=1 went out, not by the cycles that ran since (they walk drives towards enabled)
    t = status["t"]
    assert isinstance(t, float) and t < 1.0, status
    print(f"\nREADY=1 {ready.t - service.notify.created:.2f} s after start; status at t={t:.3f} s")
    first = service.notify.snapshot()[0]
    assert first == ready  # nothing (no WATCHDOG=1 either) before READY=1
    assert ready.pid == service.proc.pid  # NotifyAccess=main would accept it
    assert ready.value("STATUS") == "holding"
    assert "configuring drives" in service.log()


PACING_USEC = 1_000_000
PACING_S = PACING_USEC / 1e6
"""WatchdogSec=1 for the pacing test: CI's VM has stalled this process for 0.1 s (a clean
run faulted on overruns), which at 0.2 s would withhold a ping; 1 s rides that out."""


def test_watchdog_pings_every_half_interval_while_healthy(start: Start) -> None:
    # the overrun fault on its default (the simulation's 400 within 1000: a VM's stall
    # of ~0.1 s passes; test_stall shows the fault at the threshold); a stall beyond
    # ~0.25 s would skip half a ping interval and rightly withhold the ping
    service = start(watchdog_usec=PACING_USEC)
    ready = service.wait_ready()
    assert _call(service, "move", position=0.002)["to"] == 0.002  # a busy cycle: still healthy
    time.sleep(5.5)
    assert service.alive(), service.log()
    status = _call(service, "status")
    assert status["state"] in ("moving", "holding"), status
    times = service.notify.watchdog_times(ready.t)
    assert len(times) >= 10, service.notify.snapshot()
    gaps = [times[0] - ready.t, *_gaps(times)]  # from READY=1 to the first, then between
    between = gaps[1:]
    print(
        f"\nWATCHDOG_USEC={PACING_USEC}: {len(times)} pings in {times[-1] - ready.t:.2f} s, "
        f"first {gaps[0] * 1e3:.1f} ms after READY=1, then gaps median "
        f"{statistics.median(between) * 1e3:.1f} ms, min {min(between) * 1e3:.1f} ms, "
        f"max {max(between) * 1e3:.1f} ms"
    )
    # WATCHDOG=1 at least every WATCHDOG_USEC/2; a gap of WATCHDOG_USEC would be a kill
    assert max(gaps) < PACING_S, gaps
    assert statistics.median(gaps) <= 0.6 * PACING_S, gaps
    assert statistics.median(gaps) >= 0.25 * PACING_S, gaps  # paced, not every cycle
    assert all(d.pid == service.proc.pid for d in service.notify.snapshot())
    _stop(service)


def test_sigterm_sends_stopping_and_exits_0(start: Start) -> None:
    service = start()
    service.wait_ready()
    assert _call(service, "status")["state"] == "holding"
    stopping = _stop(service)
    time.sleep(0.1)  # anything the daemon sent last has been read by now
    datagrams = service.notify.snapshot()
    assert datagrams[-1] == stopping  # the last word, nothing after it
    assert stopping.pid == service.proc.pid
    assert sum("READY=1" in d.lines for d in datagrams) == 1
    assert "drives disabled, NMT stopped" in service.log()
    assert not service.socket_path.exists()
    # every datagram is KEY=VALUE lines systemd knows; STATUS= is there, for humans
    for d in datagrams:
        for line in d.lines:
            key, eq, _ = line.partition("=")
            assert eq and key in KEYS, d
    statuses = [s for d in datagrams if (s := d.value("STATUS")) is not None]
    assert statuses, datagrams
    for text in statuses:
        assert text.isprintable() and 0 < len(text) <= 200, text
        assert re.search(r"[A-Za-z]{4}", text) and text[0] not in "{[(", text


def test_watchdog_pid_of_another_process_means_no_pings(start: Start) -> None:
    service = start(watchdog_pid="1")  # systemd watching some other process: not ours
    ready = service.wait_ready()
    time.sleep(5 * WATCHDOG_S)
    assert service.alive(), service.log()
    assert service.notify.watchdog_times(ready.t) == []
    _stop(service)


def _fault_by_overcurrent(service: Service) -> tuple[float, str]:
    """A real drive fault, from outside: with drives.torque_max_nm=1.5 the controller may
    ask for more than the simulated EPOS3's fixed 0.75 N·m overcurrent trip, and this
    move does: EMCY 0x2310, the drive goes to FAULT, the daemon latches the fault."""
    move = _call(service, "move", position=0.2, vmax=2.0, amax=200.0, jmax=1e5, smax=1e6)
    assert move["to"] == 0.2
    deadline = time.monotonic() + 3.0
    while True:
        status = _call(service, "status")
        if status["state"] == "faulted":
            fault = status["fault"]
            assert isinstance(fault, str)
            return time.monotonic(), fault
        assert time.monotonic() < deadline, f"no fault within 3 s: {status}"
        time.sleep(0.02)


def test_a_drive_fault_keeps_the_watchdog_fed_and_shows_in_status(start: Start) -> None:
    """A latched drive fault is the daemon's to report and ``reset``'s to clear: the cycle
    is healthy, so WATCHDOG=1 goes on (else systemd would restart the daemon, re-enable
    the drives and lose the fault), and STATUS= says what is wrong."""
    # the fast move's limits are the configuration's: a move may not exceed them
    fast = ("move.vmax=2.0", "move.amax=200.0", "move.jmax=1e5", "move.smax=1e6")
    # 1.5 N·m needs 60 A at 0.025 N·m/A: the configuration must say the drive can give it
    over = ("drives.torque_max_nm=1.5", "drives.current_limit_a=60", *fast)
    service = start(*(a for kv in over for a in ("--set", kv)))
    ready = service.wait_ready()
    time.sleep(3 * WATCHDOG_S)
    faulted_at, fault = _fault_by_overcurrent(service)
    assert "EMCY 0x2310" in fault, fault
    time.sleep(5 * WATCHDOG_S)  # systemd would have killed it by now without pings
    status = _call(service, "status")
    assert status["state"] == "faulted" and status["fault"] == fault, status
    after = service.notify.watchdog_times(faulted_at)
    assert len(after) >= 5 and max(_gaps([faulted_at, *after])) < WATCHDOG_S, after
    assert service.alive(), service.log()
    lines = [d.value("STATUS") or "" for d in service.notify.snapshot() if d.t > ready.t]
    assert any(text.startswith("faulted: ") and "EMCY 0x2310" in text for text in lines), lines
    reset_at = time.monotonic()
    assert _call(service, "reset")["state"] == "disabled"
    shown = service.notify.wait_for("STATUS=disabled", 1.0, after=reset_at)
    print(f"\nfaulted ({fault}); STATUS=disabled {shown.t - reset_at:.3f} s after reset")
    _stop(service)
