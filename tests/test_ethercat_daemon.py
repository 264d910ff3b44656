"""Hardware-in-loop over EtherCAT: ``dmcd run`` with ``drives.bus: ethercat`` against
``dmcd sim-drives --bus ethercat``, both real subprocesses in a private network namespace
on a veth pair (tests/ethercat_netns.py; nothing leaves the machine), driven over the
daemon's real Unix socket (a filesystem socket in the test's tmp dir: reachable from
outside the namespace).

The cart's true position comes from the slaves' process (``sim-drives`` prints a
``state`` event on SIGUSR1); their AL state changes and SM watchdog expiries are its
``al_state`` / ``watchdog`` events. These are real-time tests, each bounded.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.ethercat_netns import VethNs, veth  # noqa: F401 - the fixture
from tests.test_daemon import Rpc, wait_for_socket

ROOT = Path(__file__).resolve().parent.parent
TOLERANCE_M = 3e-6  # simulation.settle_tolerance_m
# the slaves are a Python process on a shared host: a frame can come back late by more
# than a real chain's 0.4 ms; waiting up to 50 ms for it makes such a cycle an overrun
# (the clock skips the deadlines it missed, the slaves' cart keeps wall-clock time)
# instead of missing feedback, so the verdict does not depend on how the host scheduled
RX_TIMEOUT = "drives.rx_timeout_s=0.05"
WATCHDOG_MS = 200  # drives.heartbeat_timeout_ms: the slaves' SM watchdog on EtherCAT
AL_SAFE_OP_ERROR, AL_WATCHDOG = 0x14, 0x001B


def _env() -> dict[str, str]:
    # this checkout's dmcd in every process (not whatever is pip-installed)
    path = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1"}


@dataclass
class Slaves:
    """The ``sim-drives`` process and its stdout (one JSON event a line, in a file)."""

    proc: subprocess.Popen[bytes]
    out: Path

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        lines = self.out.read_text().splitlines()
        docs = [json.loads(line) for line in lines if line.startswith("{")]
        return [d for d in docs if kind is None or d["event"] == kind]

    def wait_for(
        self, test: Callable[[list[dict[str, Any]]], bool], timeout_s: float, what: str
    ) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout_s
        while True:
            events = self.events()
            if test(events):
                return events
            assert time.monotonic() < deadline, f"sim-drives: no {what} in {timeout_s} s"
            time.sleep(0.02)

    def state(self) -> dict[str, Any]:
        """The cart and the slaves now (SIGUSR1 → a ``state`` event)."""
        before = len(self.events("state"))
        self.proc.send_signal(signal.SIGUSR1)
        events = self.wait_for(lambda ev: sum(e["event"] == "state" for e in ev) > before,
                               5.0, "state event")  # fmt: skip
        return [e for e in events if e["event"] == "state"][-1]


@dataclass
class Rig:
    v: VethNs
    slaves: Slaves
    daemon: subprocess.Popen[bytes]
    socket: Path
    stderr: Path


@contextlib.contextmanager
def rig(v: VethNs, tmp_path: Path, *sets: str) -> Iterator[Rig]:
    """The slaves on ``slaves_if``, then ``dmcd run`` on ``master_if`` with ``--set`` SETS;
    both killed at the end if still running."""
    out, err, sock = tmp_path / "slaves.out", tmp_path / "stderr", tmp_path / "dmcd.sock"
    # the slaves stand in for drives, whose timing no other load on the PC disturbs: at
    # SCHED_FIFO below the master's (80), as test_cross_process runs its CAN drives
    sim_argv = [sys.executable, "-m", "dmcd.cli", "sim-drives", "--bus", "ethercat",
                "--channel", v.slaves_if, "--fifo-priority", "70"]  # fmt: skip
    with out.open("wb") as f, (tmp_path / "slaves.err").open("wb") as e:
        sim = subprocess.Popen(v.ns.command(sim_argv), stdout=f, stderr=e, env=_env(), cwd=ROOT)
    procs = [sim]
    try:
        slaves = Slaves(sim, out)
        slaves.wait_for(lambda ev: any(x["event"] == "ready" for x in ev), 30.0, "ready")
        run_argv = [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(sock)]
        for s in ("drives.bus=ethercat", f"drives.channel={v.master_if}", RX_TIMEOUT, *sets):
            run_argv += ["--set", s]
        with err.open("wb") as e:
            daemon = subprocess.Popen(v.ns.command(run_argv), stdout=subprocess.DEVNULL,
                                      stderr=e, env=_env(), cwd=ROOT)  # fmt: skip
        procs.append(daemon)
        wait_for_socket(daemon, sock, err, timeout_s=60.0)
        yield Rig(v, slaves, daemon, sock, err)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


def _wait_state(rpc: Rpc, wanted: str, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        status: dict[str, Any] = rpc.call("status")["result"]
        if status["state"] == wanted:
            return status
        assert time.monotonic() < deadline, f"not {wanted} in {timeout_s} s: {status}"
        time.sleep(0.05)


def test_move_settles_over_ethercat_then_sigterm_exits_0(veth: VethNs, tmp_path: Path) -> None:  # noqa: F811
    with rig(veth, tmp_path) as r:
        rpc = Rpc(r.socket, timeout_s=40.0)
        try:
            status = rpc.call("status")["result"]
            assert status["state"] == "holding"
            assert [d["state"] for d in status["drives"]] == ["OPERATION_ENABLED"] * 2
            target = status["position"] + 0.01
            move = rpc.call("move", position=target)["result"]
            assert 2.0 < move["duration"] < 3.0  # the Figure 3 limits over 1 cm
            assert "result" in rpc.call("wait", until="settled", timeout=30)
            status = rpc.call("status")["result"]
            assert status["state"] == "holding" and status["settled"]
            assert abs(status["position"] - target) <= TOLERANCE_M
            cart = r.slaves.state()
            true_m = cart["x_m"]  # the cart and the daemon both start at x = 0
            print(f"settled: encoders {status['position'] - target:+.2e} m, cart "
                  f"{true_m - target:+.2e} m from the target")  # fmt: skip
            assert abs(true_m - target) <= TOLERANCE_M
            assert cart["al_status"] == [8, 8] and cart["dropped_frames"] == 0
            assert status["cycle"]["cycles"] > 2000
        finally:
            rpc.close()
        r.daemon.send_signal(signal.SIGTERM)
        assert r.daemon.wait(timeout=15) == 0
        assert "drives disabled" in r.stderr.read_text()
        assert not r.socket.exists()
        # the master's close: the slaves to PRE-OP (outputs no longer valid)
        pre_op = r.slaves.wait_for(
            lambda ev: sum(e["event"] == "al_state" and e["state"] == "PRE-OP" for e in ev) >= 4,
            5.0, "PRE-OP at the master's close")  # fmt: skip
        assert pre_op[-1]["al_status_code"] == 0


def test_stalled_slaves_fault_and_reset_recovers(veth: VethNs, tmp_path: Path) -> None:  # noqa: F811
    """The slaves' process stopped for 0.3 s (> 3 cycles' rx timeout, > the SM watchdog):
    the daemon faults on missing feedback, the slaves trip their watchdog (SAFE-OP +
    0x001B, torque off); ``reset`` acknowledges the AL error and brings them back to OP,
    ``enable`` back to holding."""
    with rig(veth, tmp_path, f"drives.heartbeat_timeout_ms={WATCHDOG_MS}") as r:
        rpc = Rpc(r.socket, timeout_s=40.0)
        try:
            assert rpc.call("status")["result"]["state"] == "holding"
            r.slaves.proc.send_signal(signal.SIGSTOP)
            time.sleep(0.3)
            r.slaves.proc.send_signal(signal.SIGCONT)
            status = _wait_state(rpc, "faulted", 10.0)
            assert "feedback missing" in status["fault"], status["fault"]
            tripped = r.slaves.wait_for(
                lambda ev: sum(e["event"] == "watchdog" for e in ev) >= 2, 5.0, "watchdog"
            )
            for e in (e for e in tripped if e["event"] == "watchdog"):
                assert e["al_status"] == AL_SAFE_OP_ERROR and e["al_status_code"] == AL_WATCHDOG
                assert e["torque_nm"] == 0.0
            reset = rpc.call("reset")
            assert "result" in reset, reset
            # the CiA 402 fault reset goes out in the next cycles' controlword
            assert _wait_state(rpc, "disabled", 5.0)["fault"] is None
            assert "result" in rpc.call("enable")
            status = _wait_state(rpc, "holding", 10.0)
            assert [d["state"] for d in status["drives"]] == ["OPERATION_ENABLED"] * 2
            cart = r.slaves.state()
            assert cart["al_status"] == [8, 8] and cart["al_status_code"] == [0, 0]
            assert cart["cia402"] == ["OPERATION_ENABLED"] * 2
        finally:
            rpc.close()
        r.daemon.send_signal(signal.SIGTERM)
        assert r.daemon.wait(timeout=15) == 0


def test_sigkill_mid_move_leaves_the_slaves_safe_op_watchdog_torque_off(
    veth: VethNs,  # noqa: F811
    tmp_path: Path,
) -> None:
    with rig(veth, tmp_path, f"drives.heartbeat_timeout_ms={WATCHDOG_MS}") as r:
        rpc = Rpc(r.socket, timeout_s=40.0)
        try:
            start = rpc.call("status")["result"]["position"]
            rpc.call("move", position=start + 0.05)  # 4.3 s
            time.sleep(1.5)
            moving = rpc.call("status")["result"]
            assert moving["motion"] == "move" and moving["velocity"] > 0.005
        finally:
            rpc.close()
        killed = time.time()
        r.daemon.send_signal(signal.SIGKILL)
        r.daemon.wait(timeout=10)
        events = r.slaves.wait_for(
            lambda ev: sum(e["event"] == "watchdog" for e in ev) >= 2, 10.0, "watchdog"
        )
        trips = [e for e in events if e["event"] == "watchdog"]
        for e in trips:
            assert e["al_status"] == AL_SAFE_OP_ERROR and e["al_status_code"] == AL_WATCHDOG
            assert e["torque_nm"] == 0.0
        states = [e for e in events if e["event"] == "al_state"][-2:]
        assert {(e["state"], e["al_status_code"]) for e in states} == {("SAFE-OP", AL_WATCHDOG)}
        cart = r.slaves.state()
        assert cart["torques_nm"] == [0.0, 0.0] and cart["al_status"] == [0x14, 0x14]
        delays = [e["after_last_master_frame_s"] for e in trips]
        since_kill = [e["wall"] - killed for e in trips]
        print(f"SM watchdog {WATCHDOG_MS} ms: SAFE-OP + 0x001B after the master's last frame "
              f"{', '.join(f'{d * 1e3:.1f}' for d in delays)} ms; after the SIGKILL "
              f"{', '.join(f'{d * 1e3:.1f}' for d in since_kill)} ms")  # fmt: skip
        # not a timing test: only that the watchdog, not something slower, took the
        # torque off (a generous bound for a loaded shared host: the slaves check between
        # frames, a descheduled process checks late)
        assert all(WATCHDOG_MS / 1e3 <= d < WATCHDOG_MS / 1e3 + 2.0 for d in delays), delays


LRW, FPRD, FPWR = 12, 4, 5
MAILBOX_OUT, MAILBOX_IN = 0x1000, 0x1080  # the slaves' SM0 / SM1 (their SII)
SM0_STATUS, SM1_STATUS = 0x0805, 0x080D


def _datagrams(payload: bytes) -> list[tuple[int, int]]:
    """(command, ADO: the register offset) of each datagram of an EtherCAT payload."""
    out: list[tuple[int, int]] = []
    at = 2  # the EtherCAT header (length, type)
    while at + 10 <= len(payload):
        command, _index, _adp, ado, length = struct.unpack_from("<BBHHH", payload, at)
        out.append((command, ado))
        at += 10 + (length & 0x07FF) + 2  # header, data, working counter
        if not length & 0x8000:  # no datagram follows
            break
    return out


def _master_frames(path: Path) -> list[tuple[float, list[tuple[int, int]]]]:
    """The master's frames in the capture (the slaves' replies, with bit 1 of the source
    MAC's first byte set as an ESC returns them, left out): stamp, datagrams."""
    import dpkt  # type: ignore[import-untyped]

    frames = []
    with path.open("rb") as f:
        for ts, buf in dpkt.pcap.Reader(f):
            eth = dpkt.ethernet.Ethernet(buf)
            if eth.type == 0x88A4 and not eth.src[0] & 0x02:
                frames.append((float(ts), _datagrams(bytes(eth.data))))
    return frames


def _is_mailbox(command: int, ado: int) -> bool:
    return command in (FPRD, FPWR) and (
        MAILBOX_OUT <= ado < MAILBOX_IN + 0x80 or ado in (SM0_STATUS, SM1_STATUS)
    )


def test_one_process_data_frame_per_cycle_mailbox_only_between(
    veth: VethNs,  # noqa: F811
    tmp_path: Path,
) -> None:
    """A pcap of the master's interface while ``dmcd run`` holds (tests/ethercat_capture.py,
    read back with dpkt): frames with an LRW between two status calls, against the
    daemon's cycle counter; no mailbox datagram in a process-data frame."""
    pcap = tmp_path / "master.pcap"
    with rig(veth, tmp_path) as r:
        capture = subprocess.Popen(
            r.v.ns.command([sys.executable, str(ROOT / "tests" / "ethercat_capture.py"),
                            r.v.master_if, str(pcap)]),
            stdout=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        try:
            assert capture.stdout is not None and capture.stdout.readline().strip() == "ready"
            rpc = Rpc(r.socket)
            try:
                asked0 = time.time()
                c0 = rpc.call("status")["result"]["cycle"]["cycles"]
                answered0 = time.time()
                time.sleep(2.5)  # > 2000 cycles: at least two anomaly reports (mailbox)
                asked1 = time.time()
                c1 = rpc.call("status")["result"]["cycle"]["cycles"]
                answered1 = time.time()
            finally:
                rpc.close()
            time.sleep(0.2)
        finally:
            capture.send_signal(signal.SIGTERM)
            capture.wait(timeout=10)
    frames = _master_frames(pcap)
    pd = [(t, d) for t, d in frames if any(c == LRW for c, _ in d)]
    mailbox = [(t, d) for t, d in frames if any(_is_mailbox(c, a) for c, a in d)]
    cycles = c1 - c0
    # the cycles counted lie between the first call's request and the second's answer;
    # every one of them lies outside the calls' own round trips
    outer = sum(asked0 <= t <= answered1 for t, _ in pd)
    inner = sum(answered0 <= t <= asked1 for t, _ in pd)
    mb = sum(answered0 <= t <= asked1 for t, _ in mailbox)
    print(f"{cycles} cycles: {inner}..{outer} process-data frames, {mb} mailbox frames; "
          f"{len(frames)} master frames captured in all")  # fmt: skip
    assert cycles > 2000
    assert inner <= cycles + 1 and outer >= cycles - 1
    assert all(c == LRW for _, d in pd for c, _ in d)  # nothing else rides with the LRW
    assert mb >= 2  # the mailbox is read (EMCY) between cycles: each slave's, per report
    # and nothing else goes out while holding: every frame is the cycle's or a mailbox read
    assert sum(answered0 <= t <= asked1 for t, _ in frames) == inner + mb
