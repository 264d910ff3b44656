"""Hardware-in-loop: steps while moving, a jog, set_limits and a refused reversal on a real
``dmcd run`` (the embedded default, soft limits [-0.01, 0.1] m), over its Unix socket, with
telemetry subscribed at 1 kHz.

The verdicts do not depend on how the host schedules the test or the daemon: the steps
are seconds apart where a move lasts several (a stall of tens of ms moves a switch, it
never makes a step arrive at rest); the reference is judged on pairs of consecutive cycles
by the cycle number the telemetry carries (a dropped frame or skipped deadlines leave a
pair out, at least half of the cycles' pairs must be there); positions are judged at rest.
The same logic, deterministic, is in tests/test_retarget.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dmcd.trajectory import Limits
from tests.reference_checks import check_continuous
from tests.test_daemon import Rpc, wait_for_socket

TOLERANCE_M = 3e-6
LIMITS = Limits(0.04, 0.02, 0.03, 0.1)  # the embedded default's move.*
PERIOD_S = 1e-3
SOFT = ("--set", "daemon.soft_min_m=-0.01", "--set", "daemon.soft_max_m=0.1")


class Telemetry:
    """A 1 kHz subscriber read by a thread: (cycle, x_ref, v_ref, a_ref) per notification."""

    def __init__(self, path: Path) -> None:
        self.rpc = Rpc(path, timeout_s=5.0)
        self.samples: list[tuple[int, float, float, float]] = []
        self.stop = threading.Event()
        sub = self.rpc.call("subscribe", fields=["cycle", "x_ref", "v_ref", "a_ref"],
                            rate_hz=1000)  # fmt: skip
        assert sub["result"]["rate_hz"] == 1000
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while not self.stop.is_set():
            try:
                doc = self.rpc.read()
            except (OSError, AssertionError, ValueError):
                return
            if doc.get("method") == "telemetry":
                p = doc["params"]
                self.samples.append((p["cycle"], p["x_ref"], p["v_ref"], p["a_ref"]))

    def close(self) -> None:
        self.stop.set()
        self.rpc.sock.close()
        self.thread.join(timeout=10)


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[Path]:
    path = tmp_path / "dmcd.sock"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with (tmp_path / "stderr").open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path), *SOFT],
            stdout=subprocess.DEVNULL, stderr=err, env=env,
        )  # fmt: skip
    try:
        wait_for_socket(proc, path, tmp_path / "stderr")
        yield path
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


def ok(doc: dict[str, Any]) -> dict[str, Any]:
    assert "result" in doc, doc
    result: dict[str, Any] = doc["result"]
    return result


def settle(rpc: Rpc) -> dict[str, Any]:
    """The status at the cycle the daemon found the cart settled (wait's answer)."""
    return ok(rpc.call("wait", until="settled", timeout=40))


def test_steps_jog_set_limits_and_a_refused_reversal_on_the_real_daemon(daemon: Path) -> None:
    rpc = Rpc(daemon, timeout_s=60.0)
    watch = Telemetry(daemon)
    try:
        assert ok(rpc.call("status"))["state"] == "holding"
        # the steps: 0.05 m, after 1 s 0.02, after 0.6 s 0.09, after 0.3 s 0.085
        first = ok(rpc.call("move", position=0.05))
        assert "retargeted" not in first and first["duration"] > 4.0
        for x1, pause in ((0.02, 1.0), (0.09, 0.6), (0.085, 0.3)):
            time.sleep(pause)
            step = ok(rpc.call("move", position=x1))
            assert step["retargeted"] is True and step["to"] == x1
        status = settle(rpc)
        assert abs(status["true_position"] - 0.085) <= TOLERANCE_M
        assert status["target"] == 0.085 and status["fault"] is None

        # a jog and its stop, then a jog that ends with its own stop inside soft_max
        jog = ok(rpc.call("jog", velocity=-0.01))
        assert jog["retargeted"] is False and jog["stop_position"] >= -0.01
        time.sleep(1.0)
        assert ok(rpc.call("status"))["motion"] == "jog"
        stop = ok(rpc.call("stop"))
        assert stop["stopped"] is False
        status = settle(rpc)
        assert status["stop_reason"] == "stop requested" and status["position"] < 0.08
        to_limit = ok(rpc.call("jog", velocity=0.03))
        # a following-error window (0.5 mm) inside soft_max, near it (the latest cycle's
        # stop: tests/test_retarget.py and tests/test_jog.py check that property)
        assert 0.1 - 1e-3 < to_limit["stop_position"] <= 0.1 - 0.5e-3
        status = settle(rpc)
        assert (
            status["stop_reason"].startswith("jog: ") and "soft_max 0.1 m" in status["stop_reason"]
        )
        # at rest on the planned stop's end (settled: within the tolerance of it), inside
        assert status["target"] == to_limit["stop_position"] and status["fault"] is None

        # set_limits mid-move: the running move is re-planned under the override
        going = ok(rpc.call("move", position=0.0))
        time.sleep(1.5)
        before = ok(rpc.call("status"))
        lowered = ok(rpc.call("set_limits", vmax=0.01))
        assert lowered["replanned"] == "move", (going, before, lowered)
        assert lowered["limits"]["vmax"] == 0.01
        assert ok(rpc.call("status"))["limits"]["vmax"] == 0.01
        status = settle(rpc)
        assert status["target"] == 0.0 and status["fault"] is None
        assert ok(rpc.call("set_limits"))["limits"]["vmax"] == 0.04

        # a reversal at speed that would overshoot soft_max: refused, the move arrives
        ok(rpc.call("move", position=0.095))
        time.sleep(2.5)
        refused = rpc.call("move", position=0.03, amax=0.004)["error"]
        assert refused["code"] == -32001, refused
        assert "beyond soft_max 0.1 m" in refused["message"]
        running = ok(rpc.call("status"))
        assert running["motion"] == "move" and running["target"] == 0.095
        status = settle(rpc)
        assert status["target"] == 0.095 and status["fault"] is None
    finally:
        watch.close()
        rpc.close()
    judged, total = check_continuous(watch.samples, LIMITS, PERIOD_S)
    span = watch.samples[-1][0] - watch.samples[0][0]
    assert span > 20_000 and judged >= span // 2, (judged, total, span)
