"""SOEM as the judge of the simulated EPOS3 EtherCAT slaves (pysoem alone, no dmcd master).

``dmcd sim-drives --bus ethercat`` on one end of a veth pair and
``tests/ethercat_soem_probe.py`` (pysoem) on the other, both inside a private network
namespace (tests/ethercat_netns.py). Skipped, with the reason, only where no namespace
can be made or pysoem is not installed (CI: ``pip install .[ethercat]``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.ethercat_netns import VethNs, veth

__all__ = ["veth"]
PROBE = Path(__file__).with_name("ethercat_soem_probe.py")
ROOT = Path(__file__).resolve().parent.parent

pytest.importorskip("pysoem", reason="needs pysoem: pip install .[ethercat]")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture
def slaves(veth: VethNs) -> Iterator[tuple[VethNs, subprocess.Popen[str]]]:
    """The simulated chain, running until the test ends (then SIGTERM, its output kept)."""
    argv = veth.ns.command([sys.executable, "-m", "dmcd.cli", "sim-drives", "--bus", "ethercat",
                            "--channel", veth.slaves_if, "--fifo-priority", "70"])  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=ROOT)  # fmt: skip
    try:
        assert proc.stdout is not None
        ready = json.loads(proc.stdout.readline() or "{}")
        assert ready.get("event") == "ready", proc.stderr.read() if proc.stderr else ""
        yield veth, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _probe(veth: VethNs, *args: str) -> dict[str, Any]:
    argv = veth.ns.command([sys.executable, str(PROBE), veth.master_if, *args])
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120, env=_env())
    assert done.returncode == 0, done.stderr
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def _events(proc: subprocess.Popen[str]) -> list[dict[str, Any]]:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def test_soem_finds_configures_and_cycles_the_two_slaves(
    slaves: tuple[VethNs, subprocess.Popen[str]],
) -> None:
    veth, proc = slaves
    r = _probe(veth, "--cycles", "1000")
    assert r["found"] == 2
    assert r["identity"] == [[0xFB, 0x64400000, 0x00010000]] * 2
    for coe in r["coe"]:
        assert coe["device_type"] == 0x00020192  # CiA 402, servo drive
        assert coe["identity"][:2] == [0xFB, 0x64400000]
        assert coe["modes"] & (1 << 9)  # CST
        assert coe["modes"] == 0x3E5
        assert coe["name"] == "EPOS3 70/10"  # a normal (not expedited) upload
    assert r["coe"][0]["identity"][3] != r["coe"][1]["identity"][3]  # two serial numbers
    assert r["abort"] == 0x06020000  # no such object
    assert r["sizes"] == [[4, 12], [4, 12]]  # the mapping written in PRE-OP
    assert r["io_map_bytes"] == 32
    assert r["safe_op"] == 4 and r["op"] == 8
    assert r["expected_wkc"] == 6  # per slave: outputs written (+2), inputs read (+1)
    assert r["wrong_wkc"] == 0
    assert [sw & 0x6F for sw in r["statuswords"]] == [0x27, 0x27]  # Operation enabled
    assert all(p > 0 for p in r["positions"])  # a positive torque moved the cart forward
    states = [(e["slave"], e["state"]) for e in _events(proc) if e["event"] == "al_state"]
    for slave in (1, 2):
        assert [s for n, s in states if n == slave] == ["PRE-OP", "SAFE-OP", "OP"]


def test_the_sm_watchdog_takes_the_torque_off_when_the_master_falls_silent(
    slaves: tuple[VethNs, subprocess.Popen[str]],
) -> None:
    veth, proc = slaves
    watchdog_s = 0.05
    r = _probe(veth, "--cycles", "100", "--watchdog-ms", str(watchdog_s * 1e3))
    assert r["op"] == 8 and r["wrong_wkc"] == 0
    assert r["after_silence"] == [[0x14, 0x001B]] * 2  # SAFE-OP + error, SM watchdog
    events = _events(proc)
    fired = [e for e in events if e["event"] == "watchdog"]
    assert sorted(e["slave"] for e in fired) == [1, 2]
    for e in fired:
        assert e["al_status"] == 0x14 and e["al_status_code"] == 0x001B
        assert e["torque_nm"] == 0.0 and e["cia402"] == "FAULT"
        assert e["after_last_process_frame_s"] >= watchdog_s  # never before its time


def test_the_slaves_survive_their_link_going_down_and_answer_when_it_comes_back(
    slaves: tuple[VethNs, subprocess.Popen[str]],
) -> None:
    """A pulled cable: a real slave waits for the link; so must the simulated ones."""
    veth, proc = slaves
    veth.ns.ip("link", "set", veth.slaves_if, "down")
    time.sleep(0.3)
    veth.ns.ip("link", "set", veth.slaves_if, "up")
    assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
    r = _probe(veth, "--cycles", "50")
    assert r["found"] == 2 and r["wrong_wkc"] == 0
    assert proc.poll() is None
