"""Across processes: the simulated drives (``dmcd sim-drives``) outlive a killed master.

A python-can-remote server on loopback carries the bus between three processes: the
server, the simulated drives, and a master that sets them up over SDO, enables them and
holds a torque through the normal cycle (``dmcd.drives.canopen_backend``). The master is
killed with SIGKILL; the drives must see its heartbeat vanish and take the torque off
within the configured heartbeat timeout.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

pytest.importorskip("can_remote")

TIMEOUT_S = 0.5  # drives.heartbeat_timeout_ms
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
        for proc in (master, sim):
            if proc is not None and proc.poll() is None:
                proc.kill()
            if proc is not None:
                proc.wait(timeout=10)
                for stream in (proc.stdout, proc.stderr):
                    if stream is not None:
                        stream.close()
