"""Hardware-in-loop: ``dmcd run`` as a real subprocess, driven over its real Unix socket.

The daemon runs the embedded default (two simulated EPOS3 drives on a virtual bus, in
real time); these are the few tests that wait on the wall clock, each bounded.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

TOLERANCE_M = 3e-6  # simulation.settle_tolerance_m


class Rpc:
    """A minimal JSON-RPC client over the daemon's socket (newline-delimited)."""

    def __init__(self, path: Path, timeout_s: float = 10.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        self.sock.connect(str(path))
        self.file = self.sock.makefile("rwb")
        self.next_id = 0

    def send_raw(self, data: bytes) -> None:
        self.file.write(data)
        self.file.flush()

    def read(self) -> dict[str, Any]:
        line = self.file.readline()
        assert line, "the daemon closed the connection"
        doc = json.loads(line)
        assert isinstance(doc, dict)
        return doc

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        self.send_raw(json.dumps({"jsonrpc": "2.0", "id": self.next_id, "method": method,
                                  "params": params}).encode() + b"\n")  # fmt: skip
        while True:
            doc = self.read()
            if doc.get("id") == self.next_id:
                return doc

    def close(self) -> None:
        self.file.close()
        self.sock.close()


@contextlib.contextmanager
def running(
    tmp_path: Path, *args: str, pythonpath: Path | None = None
) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    """``dmcd run ARGS`` on a socket in ``tmp_path``, killed at the end if still running;
    ``pythonpath``: the checkout whose dmcd runs (default: the installed one)."""
    path = tmp_path / "dmcd.sock"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    # stderr to a file, not a pipe: a pipe nobody drains fills up (64 KiB) mid-test
    with (tmp_path / "stderr").open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path), *args],
            stdout=subprocess.DEVNULL, stderr=err, env=env,
        )  # fmt: skip
    try:
        wait_for_socket(proc, path, tmp_path / "stderr")
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    with running(tmp_path) as started:
        yield started


def wait_for_socket(
    proc: subprocess.Popen[Any], path: Path, log: Path | None = None, timeout_s: float = 30.0
) -> None:
    """Until the daemon ``proc`` has opened its socket ``path``, at most ``timeout_s``; if
    it ended first, the end of its stderr file ``log`` says why."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            said = log.read_text(errors="replace")[-3000:] if log is not None else ""
            raise AssertionError(f"dmcd run exited ({proc.returncode}) at start: {said}")
        assert time.monotonic() < deadline, f"the daemon did not open its socket in {timeout_s} s"
        time.sleep(0.05)


def stderr_of(path: Path) -> str:
    """What the daemon whose socket is ``path`` wrote to stderr so far."""
    return (path.parent / "stderr").read_text(errors="replace")


def test_move_settles_then_sigterm_disables_and_exits_0(
    daemon: tuple[subprocess.Popen[bytes], Path],
) -> None:
    proc, path = daemon
    rpc = Rpc(path)
    try:
        status = rpc.call("status")["result"]
        assert status["state"] == "holding"
        assert [d["state"] for d in status["drives"]] == ["OPERATION_ENABLED"] * 2
        start = status["position"]
        move = rpc.call("move", position=0.05)["result"]
        assert move["to"] == 0.05 and move["from"] == pytest.approx(start, abs=1e-5)
        assert 4.0 < move["duration"] < 4.5  # the Figure 3 limits over 5 cm
        # a limit above the configuration's is refused while moving too; the move goes on
        assert rpc.call("move", position=0.05, vmax=1.0)["error"]["code"] == -32602
        rpc.sock.settimeout(40.0)
        settled = rpc.call("wait", until="settled", timeout=30)
        assert "result" in settled, settled
        status = rpc.call("status")["result"]
        assert status["state"] == "holding" and status["settled"]
        assert abs(status["true_position"] - 0.05) <= TOLERANCE_M
        assert abs(status["position"] - 0.05) <= TOLERANCE_M
        assert status["cycle"]["cycles"] > 4000
    finally:
        rpc.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=15) == 0
    err = stderr_of(path)
    assert "drives disabled, NMT stopped" in err
    assert not path.exists()  # the socket is removed on the way out


def test_errors_over_the_socket_and_a_subscriber_next_to_a_commander(
    daemon: tuple[subprocess.Popen[bytes], Path],
) -> None:
    _, path = daemon
    commander, watcher = Rpc(path), Rpc(path)
    try:
        sub = watcher.call("subscribe", fields=["t", "x", "state"], rate_hz=100)
        assert sub["result"]["rate_hz"] == 100
        commander.send_raw(b'{"jsonrpc": "2.0", "id": 6, "method": "move", "params": '
                           b'{"position": 1e400}}\n')  # fmt: skip
        huge = commander.read()
        assert huge["id"] == 6 and huge["error"]["code"] == -32602
        commander.send_raw(b'{"jsonrpc": "2.0", "id": 7, "method": "move", "params": '
                           b'{"position": NaN}}\n')  # fmt: skip
        assert commander.read()["error"]["code"] == -32700
        assert commander.call("fly")["error"]["code"] == -32601
        err = commander.call("move", position=5.0)["error"]
        assert err["code"] == -32001 and "soft limits" in err["message"]
        assert "result" in commander.call("move", position=0.001)
        notes: list[dict[str, Any]] = []
        while len(notes) < 50:
            doc = watcher.read()
            if doc.get("method") == "telemetry":
                notes.append(doc["params"])
        ts = [n["t"] for n in notes]
        assert all(b > a for a, b in itertools.pairwise(ts))  # live, in order
        assert 0.005 < (ts[-1] - ts[0]) / (len(ts) - 1) < 0.03  # about 100 Hz
        assert commander.call("status")["result"]["state"] in ("moving", "holding")
        # an oversized line: one error, then the connection is closed
        commander.send_raw(b"x" * (70 * 1024) + b"\n")
        assert commander.read()["error"]["code"] == -32600
        assert commander.file.readline() == b""
    finally:
        commander.close()
        watcher.close()


def test_dmcctl_drives_the_real_daemon(daemon: tuple[subprocess.Popen[bytes], Path]) -> None:
    _, path = daemon

    def ctl(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "dmcd.cli.ctl", "--socket", str(path), *args],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    status = ctl("status", "--json")
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["state"] == "holding"
    moved = ctl("move", "0.002", "--settle", "--json")
    assert moved.returncode == 0, moved.stderr
    doc = json.loads(moved.stdout)
    assert abs(doc["status"]["true_position"] - 0.002) <= TOLERANCE_M
    refused = ctl("move", "5")
    assert refused.returncode == 1 and "soft limits" in refused.stderr


def test_stop_mid_move_is_a_planned_stop_short_of_the_target(
    daemon: tuple[subprocess.Popen[bytes], Path],
) -> None:
    _, path = daemon
    rpc = Rpc(path, timeout_s=40.0)
    try:
        start = rpc.call("status")["result"]["position"]
        rpc.call("move", position=start + 0.15)  # 6.7 s, at vmax from 3.0 s to 3.7 s
        time.sleep(3.1)
        moving = rpc.call("status")["result"]
        assert moving["motion"] == "move" and moving["velocity"] > 0.03
        stop = rpc.call("stop")["result"]
        assert not stop["stopped"] and stop["duration"] > 1.0
        assert moving["position"] < stop["position"] < start + 0.14
        assert rpc.call("status")["result"]["motion"] == "stop"
        assert rpc.call("jog", velocity=1.0)["error"]["code"] == -32602  # above vmax
        assert "result" in rpc.call("wait", until="settled", timeout=30)
        status = rpc.call("status")["result"]
        assert status["motion"] == "hold" and status["stop_reason"] == "stop requested"
        assert abs(status["true_position"] - stop["position"]) <= TOLERANCE_M
        assert rpc.call("stop")["result"] == {
            "stopped": True, "position": stop["position"], "duration": 0.0
        }  # fmt: skip
    finally:
        rpc.close()


def test_track_a_sine_then_stop_it_and_refuse_bad_references(
    daemon: tuple[subprocess.Popen[bytes], Path],
) -> None:
    _, path = daemon
    rpc = Rpc(path, timeout_s=40.0)
    try:
        hold = rpc.call("status")["result"]["target"]
        sine = {"amplitude": 0.002, "frequency": 0.5, "phase": -math.pi / 2, "offset": hold}
        bad = rpc.call("track", signal="position", function="sine", params=sine)["error"]
        assert bad["code"] == -32602 and "starts at" in bad["message"]  # a jump: refused
        sine["offset"] = hold + 0.002  # x(0) = offset - amplitude: the holding position
        fast = rpc.call("track", signal="position", function="sine",
                        params={**sine, "frequency": 5.0})["error"]  # fmt: skip
        assert fast["code"] == -32602 and "exceeds amax" in fast["message"]
        done = rpc.call("track", signal="position", function="sine", params=sine, duration=2.0)
        assert done["result"]["duration"] == 2.0
        assert rpc.call("status")["result"]["motion"] == "track"
        assert "result" in rpc.call("wait", until="idle", timeout=10)  # ends by itself
        status = rpc.call("status")["result"]
        assert status["stop_reason"] == "the track's duration ended"
        assert abs(status["target"] - hold) <= 1e-6  # one whole period: back at rest
        rpc.call("track", signal="position", function="sine", params=sine)  # open-ended
        time.sleep(0.7)
        status = rpc.call("status")["result"]
        assert status["motion"] == "track" and abs(status["velocity"]) > 1e-3
        assert abs(status["position"] - status["reference"]) < 5e-5
        stop = rpc.call("stop")["result"]
        assert not stop["stopped"]
        assert "result" in rpc.call("wait", until="settled", timeout=20)
        status = rpc.call("status")["result"]
        assert status["motion"] == "hold" and status["stop_reason"] == "stop requested"
        # settled means the encoders within 3 µm; the cart itself, behind the gear's
        # compliance that the encoders cannot see, was 4.4 µm off in one of our runs
        assert abs(status["position"] - stop["position"]) <= TOLERANCE_M
        assert abs(status["true_position"] - stop["position"]) <= 2 * TOLERANCE_M
    finally:
        rpc.close()


def test_sigterm_mid_move_stops_within_the_limits_then_exits_0(
    daemon: tuple[subprocess.Popen[bytes], Path],
) -> None:
    proc, path = daemon
    rpc = Rpc(path)
    try:
        start = rpc.call("status")["result"]["position"]
        move = rpc.call("move", position=start + 0.3)["result"]  # 10.5 s
        time.sleep(3.5)
    finally:
        rpc.close()
    asked = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=15) == 0
    took = time.monotonic() - asked
    assert took < move["duration"] - 3.5 - 2.0  # it did not run the move to its end
    err = stderr_of(path)
    assert "stopping before exit" in err and "drives disabled, NMT stopped" in err
