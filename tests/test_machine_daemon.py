"""Hardware-in-loop: ``dmcd run --config config/sim-3axis.yaml`` as a real subprocess, three
axes of simulated EPOS3 pairs on two virtual buses in real time, driven over its real Unix
socket and by dmcctl. A few bounded wall-clock tests, as in test_daemon."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.test_daemon import Rpc, running, stderr_of

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "sim-3axis.yaml"
TOLERANCE_M = 3e-6  # simulation.settle_tolerance_m


@pytest.fixture
def machine(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    with running(tmp_path, "--config", str(CONFIG)) as started:
        yield started


def ctl(path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dmcd.cli.ctl", "--socket", str(path), *args],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def test_a_synchronised_move_arrives_in_one_cycle_and_settles_every_axis_within_3_um(
    machine: tuple[subprocess.Popen[bytes], Path],
) -> None:
    proc, path = machine
    rpc, watcher = Rpc(path), Rpc(path)
    try:
        status = rpc.call("status")["result"]
        assert status["state"] == "holding" and list(status["axes"]) == ["x", "y", "z"]
        targets = {"x": 0.01, "y": 0.04, "z": -0.03}
        # every cycle's references: no line may show one axis arrived and another not
        watcher.call("subscribe", fields=["cycle", "x_ref", "v_ref"], rate_hz=1000)
        move = rpc.call("move", positions=targets)["result"]
        assert set(move["durations"]) == set(targets)
        assert len(set(move["durations"].values())) == 1
        assert move["durations"]["x"] == move["duration"]
        assert move["optimal"]["z"] == move["duration"]  # z is the slowest (vmax 0.02)
        rpc.sock.settimeout(40.0)
        settled = rpc.call("wait", until="settled", timeout=30)
        # on a timeout, say why: each axis's motion, estimate, fault, and the daemon's log
        assert "result" in settled, (settled, rpc.call("status")["result"]["axes"],
                                     stderr_of(path)[-4000:])  # fmt: skip
        mixed, arrived_at = [], None
        watcher.sock.settimeout(5.0)
        while True:
            doc = watcher.read()
            if doc.get("method") != "telemetry":
                continue
            p = doc["params"]
            axes = p["axes"]
            at_rest = {n: axes[n]["x_ref"] == x1 and axes[n]["v_ref"] == 0.0
                       for n, x1 in targets.items()}  # fmt: skip
            if len(set(at_rest.values())) > 1:
                mixed.append((p["cycle"], at_rest))
            if all(at_rest.values()):
                arrived_at = p["cycle"]
                break
        assert not mixed, mixed[:5]
        start_k = round(move["start"] / 1e-3)
        print(f"arrived together at cycle {arrived_at}, {arrived_at - start_k} after the start "
              f"(duration {move['duration']:.6f} s)")  # fmt: skip
        assert arrived_at is not None and arrived_at - start_k <= round(move["duration"] / 1e-3) + 5
        status = rpc.call("status")["result"]
        for name, x1 in targets.items():
            err = status["axes"][name]["true_position"] - x1
            print(f"{name}: true final error {err * 1e6:+.2f} um")
            assert abs(err) <= TOLERANCE_M, (name, status["axes"][name])
    finally:
        rpc.close()
        watcher.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=15) == 0
    assert "drives disabled, NMT stopped" in stderr_of(path)


def test_a_single_axis_move_by_dmcctl_leaves_the_other_axes_holding(
    machine: tuple[subprocess.Popen[bytes], Path],
) -> None:
    _, path = machine
    rpc = Rpc(path)
    try:
        before = rpc.call("status")["result"]["axes"]
        done = ctl(path, "--axis", "y", "move", "0.06", "--settle")  # idle is not settled
        assert done.returncode == 0, done.stderr
        status: dict[str, Any] = rpc.call("status")["result"]
        for name in ("x", "z"):
            moved = status["axes"][name]["true_position"] - before[name]["true_position"]
            assert abs(moved) <= TOLERANCE_M, (name, moved)
            assert status["axes"][name]["motion"] == "hold"
        assert abs(status["axes"]["y"]["true_position"] - 0.06) <= TOLERANCE_M
        table = ctl(path, "status")
        assert table.returncode == 0 and "axis" in table.stdout
        for name in ("x", "y", "z"):
            assert f"\n  {name} " in table.stdout or f"\n{name} " in table.stdout, table.stdout
    finally:
        rpc.close()
