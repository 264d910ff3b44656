"""Across processes: the simulated drives (``dmcd sim-drives``) outlive a killed master.

A python-can-remote server on loopback carries the bus between the server, the simulated
drives, and a master: ``dmcd run`` itself, killed with SIGKILL in the middle of a move, and
a scripted master that holds a torque through the normal cycle. The drives must see the
master's heartbeat vanish and take the torque off within the configured heartbeat timeout.

The remote bus relays every frame through a Python websocket server: a SYNC → TPDO round
trip takes 0.55 ms (median; p99 1.0 ms, p99.9 2–4 ms, max 10 ms on the 2-core CI VM), so
``dmcd run`` runs here at 2 ms and tolerates feedback stalls of up to 50 ms
(``drives.max_missed_feedback=25``); the default gains are stable at 2 ms.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dmcd.schema import Config
from tests.test_daemon import Rpc

pytest.importorskip("can_remote")

TIMEOUT_S = Config().drives.heartbeat_timeout_ms / 1000.0  # the drives' consumer time
MASTER = """
import sys, time
from dmcd.config import apply_overrides
from dmcd.runtime.backends import open_backend
from dmcd.schema import Config
config = apply_overrides(Config(), ["drives.bus=remote", "drives.channel=" + sys.argv[1],
                                    "drives.rx_timeout_s=0.002"])
backend = open_backend(config, 0.0)
drives = backend.bus
print("enabled" if drives.enabled else "not enabled", flush=True)
k = 0
while True:
    drives.sync(k * 1e-3)
    drives.command(0.03, 0.01)  # an in-step torque the drives hold until told otherwise
    k += 1
    time.sleep(0.002)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def events(proc: subprocess.Popen[str], until: str, timeout_s: float) -> list[dict[str, Any]]:
    """JSON events of ``dmcd sim-drives`` up to ``until`` (bounded)."""
    assert proc.stdout is not None
    out: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        doc = json.loads(line)
        out.append(doc)
        if doc["event"] == until:
            return out
    raise AssertionError(f"no {until!r} event within {timeout_s} s: {out}")


def reap(*procs: subprocess.Popen[Any] | None) -> None:
    """Kill what still runs, wait for it, close its pipes."""
    for proc in procs:
        if proc is None:
            continue
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


@pytest.fixture
def bus_url() -> Iterator[str]:
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", "0", "-H", "127.0.0.1",
         "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 15
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline, "python-can-remote did not start"
            time.sleep(0.05)
        yield f"ws://127.0.0.1:{port}/"
    finally:
        server.kill()
        server.wait(timeout=10)


def test_drives_take_the_torque_off_when_the_master_is_killed(bus_url: str) -> None:
    sim = subprocess.Popen(
        [sys.executable, "-m", "dmcd.cli", "sim-drives", "--channel", bus_url],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    master = None
    try:
        events(sim, "ready", 20)
        master = subprocess.Popen(
            [sys.executable, "-c", MASTER, bus_url],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert master.stdout is not None
        assert master.stdout.readline().strip() == "enabled"
        time.sleep(1.0)  # the master cycles, the drives hold its torque
        master.send_signal(signal.SIGKILL)
        master.wait(timeout=10)
        got = events(sim, "torque_zero", 10)
        lost = next(e for e in got if e["event"] == "heartbeat_lost")
        zero = got[-1]
        # within the consumer timeout of the last frame the drives saw, plus one heartbeat
        # period of slack for the drives' own poll
        assert 0.0 < lost["after_last_master_frame_s"] <= TIMEOUT_S + 0.1
        assert zero["after_last_master_frame_s"] <= TIMEOUT_S + 0.1
        assert all(state != "OPERATION_ENABLED" for state in zero["states"])
    finally:
        reap(master, sim)


def test_dmcd_run_killed_mid_move_leaves_the_drives_without_torque(
    bus_url: str, tmp_path: Path
) -> None:
    period = ["--set", "period_s=0.002"]
    sim = subprocess.Popen(
        [sys.executable, "-m", "dmcd.cli", "sim-drives", "--channel", bus_url, *period],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    path = tmp_path / "dmcd.sock"
    daemon = None
    try:
        events(sim, "ready", 20)
        daemon = subprocess.Popen(
            [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path), *period,
             "--set", "drives.bus=remote", "--set", f"drives.channel={bus_url}",
             "--set", "drives.rx_timeout_s=0.0018", "--set", "drives.max_missed_feedback=25"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        deadline = time.monotonic() + 30.0
        while not path.exists():
            assert daemon.poll() is None, daemon.stderr.read().decode() if daemon.stderr else ""
            assert time.monotonic() < deadline, "dmcd run did not open its socket in 30 s"
            time.sleep(0.05)
        rpc = Rpc(path)
        try:
            assert rpc.call("status")["result"]["state"] == "holding"
            move = rpc.call("move", position=0.05)["result"]
            assert move["duration"] > 3.0
            time.sleep(1.5)  # well into the move: cruising
            status = rpc.call("status")["result"]
            assert status["state"] == "moving", status  # mid-move: the reference moves
            assert 0.0 < status["reference"] < 0.05, status
        finally:
            rpc.close()
        daemon.send_signal(signal.SIGKILL)
        killed = time.time()
        daemon.wait(timeout=10)
        got = events(sim, "torque_zero", 10)
        lost = next(e for e in got if e["event"] == "heartbeat_lost")
        zero = got[-1]
        print(
            f"dmcd run SIGKILLed mid-move: heartbeat loss seen "
            f"{lost['after_last_master_frame_s']:.3f} s, torque zero "
            f"{zero['after_last_master_frame_s']:.3f} s after the master's last frame "
            f"({zero['wall'] - killed:.3f} s after the kill; timeout {TIMEOUT_S} s)"
        )
        assert 0.0 < lost["after_last_master_frame_s"] <= TIMEOUT_S + 0.1
        assert zero["after_last_master_frame_s"] <= TIMEOUT_S + 0.1
        assert zero["wall"] - killed <= TIMEOUT_S + 0.2
        assert all(state != "OPERATION_ENABLED" for state in zero["states"])
    finally:
        reap(daemon, sim)
