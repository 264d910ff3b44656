"""The embedded daemon in real time through host stalls: SIGSTOP/SIGCONT mid-move.

``dmcd run`` (the embedded default: simulated drives on a virtual CAN bus, in the same
process) with the fast moves of the issue's soak (move.vmax=0.2 amax=2 jmax=50
smax=2000) is stopped five times for 40 ms during the cruise of a 0.4 m move, as a host
stall stops it. A real cart rolls on meanwhile; the simulated one does too (its drives
run on the master's cycle time, which jumps over the skipped deadlines), and the core
covers the elapsed time. Then: no fault (the overrun fault's default, the simulation's
400 within 1000, allows these), the deadlines really skipped, and the cart settled within
3 µm of the target (true position). One of the few tests that runs on the wall clock:
stopping a process is what it is about; the stalls are the test's, not the host's.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.test_daemon import wait_for_socket
from tests.test_socket_abuse import call

FAST = ["move.vmax=0.2", "move.amax=2", "move.jmax=50", "move.smax=2000"]
STALL_S = 0.040
STALLS_AFTER_S = (0.35, 0.65, 0.95, 1.25, 1.55)  # into the move: its cruise, 0.15 to 2 s
TARGET_M = 0.4
SETTLE_TOLERANCE_M = 3e-6

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="SIGSTOP on a Linux host")


def _status(path: Path) -> dict[str, Any]:
    doc = call(path, "status")
    assert doc is not None and "result" in doc, doc
    result: dict[str, Any] = doc["result"]
    return result


@contextlib.contextmanager
def daemon(tmp: Path, overrides: list[str]) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    """``dmcd run`` on a temporary socket; killed (and continued first) on the way out."""
    path = tmp / "dmcd.sock"
    state = tmp / "state"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "STATE_DIRECTORY": str(state),
           "XDG_STATE_HOME": str(state)}  # fmt: skip
    command = [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path)]
    for item in overrides:
        command += ["--set", item]
    log = (tmp / "daemon.log").open("wb")
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log, env=env)
    try:
        wait_for_socket(proc, path, tmp / "daemon.log")
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)  # a stopped process cannot die of SIGKILL late
            proc.kill()
        proc.wait(timeout=10)
        log.close()


def test_fast_moves_survive_host_stalls_without_a_following_error_fault(tmp_path: Path) -> None:
    with daemon(tmp_path, FAST) as (proc, path):
        deadline = time.monotonic() + 10.0
        while (start := _status(path))["state"] != "holding":
            assert time.monotonic() < deadline, start
            time.sleep(0.05)
        skipped0 = start["cycle"]["skipped"]
        moved = call(path, "move", position=TARGET_M)
        t_move = time.monotonic()
        assert "result" in moved, moved
        duration = moved["result"]["duration"]
        assert duration > max(STALLS_AFTER_S) + 0.3  # every stall lands in the cruise
        stalls: list[float] = []
        for after in STALLS_AFTER_S:
            time.sleep(max(0.0, t_move + after - time.monotonic()))
            stopped = time.monotonic()
            proc.send_signal(signal.SIGSTOP)
            time.sleep(STALL_S)
            proc.send_signal(signal.SIGCONT)
            stalls.append(time.monotonic() - stopped)
        waited = call(path, "wait", timeout_s=15.0, until="settled", timeout=10.0)
        assert waited is not None, "no answer to wait"
        status = _status(path)
        log = (tmp_path / "daemon.log").read_text()
        assert status["fault"] is None, (status["fault_detail"], log[-3000:])
        # settled: within 3 µm measured; the true position too, after the settle window
        deadline = time.monotonic() + 5.0
        while abs((status := _status(path))["true_position"] - TARGET_M) > SETTLE_TOLERANCE_M:
            assert time.monotonic() < deadline, status
            time.sleep(0.05)
        skipped = status["cycle"]["skipped"] - skipped0
        print(f"\nSIGSTOP x{len(stalls)}: {', '.join(f'{s * 1e3:.1f}' for s in stalls)} ms; "
              f"{skipped} deadlines skipped in all; settled "
              f"{abs(status['true_position'] - TARGET_M) * 1e6:.2f} µm from the target, "
              f"state {status['state']}, fault {status['fault']}")  # fmt: skip
        assert status["state"] == "holding" and status["fault"] is None, status
        assert skipped >= len(STALLS_AFTER_S) * round(0.75 * STALL_S / 1e-3)  # they happened
        assert proc.poll() is None
