"""Across processes at 1 kHz: ``dmcd run`` and ``dmcd sim-drives`` on udp_multicast.

Each test makes a private network namespace (``tests/netns.py``: loopback only, multicast
on, the route 224.0.0.0/4 dev lo) and runs every process that opens the bus inside it,
so that no datagram can reach a network; the namespace is deleted at the end.

The cross-process configuration (``CROSS``), and why:

- the default period (1 ms) and gains;
- the master's heartbeat every 20 ms, the drives' consumer timeout 200 ms: a stall of the
  master (40 ms here) plus one heartbeat period plus a stall of this VM's own (up to
  65 ms seen by ``bench/bench_floor.py``) is 125 ms, well inside; a dead master's torque
  goes off 200 ms after its last heartbeat;
- ``drives.max_missed_feedback=50``: the drives' process, descheduled by the host for up
  to 50 ms, costs repeated torques rather than a fault (they answer within 0.4 ms,
  ``drives.rx_timeout_s``, otherwise);
- ``supervisor.overrun_skipped=400``: five stalls of 40 ms skip 200 deadlines, two of
  them within any 1000 cycles; the overrun fault at its default threshold is the
  daemon's tests' (``test_daemon``, ``test_faults``), here the stalls are the point.

The drives' true cart position is read from ``dmcd sim-drives`` itself: SIGUSR1 makes it
print a ``state`` line (JSON, stdout).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.netns import GROUP, NetNs, netns  # noqa: F401 - netns is a fixture
from tests.test_daemon import Rpc, wait_for_socket

TOLERANCE_M = 3e-6
HEARTBEAT_MS = 20  # drives.master_heartbeat_ms
TIMEOUT_MS = 200  # drives.heartbeat_timeout_ms: the drives' consumer timeout
CROSS = [
    "drives.bus=udp_multicast", f"drives.channel={GROUP}",
    f"drives.master_heartbeat_ms={HEARTBEAT_MS}", f"drives.heartbeat_timeout_ms={TIMEOUT_MS}",
    "drives.max_missed_feedback=50", "supervisor.overrun_skipped=400",
]  # fmt: skip
SETS = [arg for setting in CROSS for arg in ("--set", setting)]
STALLS = 5
STALL_S = 0.040
EMCY_HEARTBEAT = 0x8130


def env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parent.parent)
    return {**os.environ, "PYTHONPATH": root, "PYTHONUNBUFFERED": "1"}


class SimDrives:
    """``dmcd sim-drives`` in the namespace; its JSON events read with a bound."""

    def __init__(self, ns: NetNs, tmp: Path) -> None:
        self.err = tmp / "sim-drives.err"
        with self.err.open("w") as err:  # the child has its own copy of the descriptor
            self.proc = subprocess.Popen(
                ns.command([sys.executable, "-m", "dmcd.cli", "sim-drives", "--channel", GROUP,
                            "--fifo-priority", "70", *SETS]),
                stdout=subprocess.PIPE, stderr=err, env=env(),
            )  # fmt: skip
        self.seen: list[dict[str, Any]] = []
        self._pending: list[dict[str, Any]] = []  # read, not yet handed out by until()
        self._partial = b""

    def _next(self, deadline: float) -> dict[str, Any] | None:
        """The next event, waiting at most until ``deadline`` (select: never blocks on a
        process that lives but says nothing)."""
        stdout = self.proc.stdout
        assert stdout is not None
        while not self._pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            ready, _, _ = select.select([stdout], [], [], remaining)
            if not ready:
                return None
            chunk = os.read(stdout.fileno(), 65536)
            if not chunk:
                return None  # it ended
            *lines, self._partial = (self._partial + chunk).split(b"\n")
            self._pending.extend(json.loads(line) for line in lines if line.strip())
        return self._pending.pop(0)

    def until(self, event: str, timeout_s: float, count: int = 1) -> list[dict[str, Any]]:
        """Events up to the ``count``-th ``event``, within ``timeout_s``."""
        out: list[dict[str, Any]] = []
        deadline = time.monotonic() + timeout_s
        while (doc := self._next(deadline)) is not None:
            out.append(doc)
            self.seen.append(doc)
            if sum(e["event"] == event for e in out) >= count:
                return out
        raise AssertionError(f"no {event!r} within {timeout_s} s: {out}; {self.err.read_text()}")

    def state(self) -> dict[str, Any]:
        """The drives' state now: the true cart position ``x_m``, speed, sim time."""
        self.proc.send_signal(signal.SIGUSR1)
        return self.until("state", 5.0)[-1]


def start_daemon(ns: NetNs, tmp: Path) -> tuple[subprocess.Popen[bytes], Path, Path]:
    path = tmp / "dmcd.sock"
    err = tmp / "dmcd-run.err"
    with err.open("w") as stderr:
        proc = subprocess.Popen(
            ns.command([sys.executable, "-m", "dmcd.cli", "run", "--socket", str(path), *SETS]),
            stdout=subprocess.DEVNULL, stderr=stderr, env=env(),
        )  # fmt: skip
    try:
        wait_for_socket(proc, path, err)
    except BaseException:
        reap(proc)
        raise
    return proc, path, err


def reap(*procs: subprocess.Popen[Any] | None) -> None:
    """Kill what still runs (a stopped process too), wait for it, close its pipes."""
    for proc in procs:
        if proc is None:
            continue
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()


@pytest.fixture
def sim(netns: NetNs, tmp_path: Path) -> Iterator[SimDrives]:  # noqa: F811 - the fixture
    drives = SimDrives(netns, tmp_path)
    try:
        drives.until("ready", 20.0)
        yield drives
    finally:
        reap(drives.proc)


def test_a_move_settles_and_stalls_of_the_master_keep_the_cart_rolling(
    netns: NetNs,  # noqa: F811 - the fixture
    sim: SimDrives,
    tmp_path: Path,
) -> None:
    daemon, path, err = start_daemon(netns, tmp_path)
    rpc: Rpc | None = None
    try:
        rpc = Rpc(path)
        status = rpc.call("status")["result"]
        assert status["state"] == "holding", status
        assert [d["state"] for d in status["drives"]] == ["OPERATION_ENABLED"] * 2
        # (a) a move, settled: the drives' true position within 3 µm
        move = rpc.call("move", position=0.05)["result"]
        assert 4.0 < move["duration"] < 4.5  # the Figure 3 limits over 5 cm
        rpc.sock.settimeout(40.0)
        assert "result" in rpc.call("wait", until="settled", timeout=30)
        true = sim.state()
        print(f"move to 0.05 m settled: true position {true['x_m'] - 0.05:+.2e} m off")
        assert abs(true["x_m"] - 0.05) <= TOLERANCE_M, true
        # (b) back, with five stalls of the master mid-move: SIGSTOP, 40 ms, SIGCONT
        skipped0 = rpc.call("status")["result"]["cycle"]["skipped"]
        move = rpc.call("move", position=0.0)["result"]
        stalls = []
        for i in range(STALLS):
            time.sleep(0.6 if i else 0.8)  # 0.8 s in: accelerating; the last at 3.2 s
            daemon.send_signal(signal.SIGSTOP)
            try:
                before = sim.state()
                time.sleep(STALL_S)
                after = sim.state()
            finally:
                daemon.send_signal(signal.SIGCONT)
            stalls.append((before, after))
        status = rpc.call("status")["result"]
        assert status["fault"] is None and status["state"] == "moving", status
        assert status["cycle"]["skipped"] - skipped0 >= STALLS * 35  # the stalls skipped
        assert "result" in rpc.call("wait", until="settled", timeout=30)
        status = rpc.call("status")["result"]
        true = sim.state()
    finally:
        if rpc is not None:
            rpc.close()
        daemon.send_signal(signal.SIGCONT)
        daemon.send_signal(signal.SIGTERM)
        try:
            code = daemon.wait(timeout=15)
        finally:
            reap(daemon)  # never left running (FIFO 80, memory locked) in a dead namespace
    for before, after in stalls:
        # no SYNC came (one already queued at the SIGSTOP may), yet the cart rolled on:
        # the drives' clock is the wall clock, the plant moved under the last torques
        assert after["syncs"] - before["syncs"] <= 1, (before, after)
        dt = after["sim_time_s"] - before["sim_time_s"]
        assert dt >= 0.5 * STALL_S, (before, after)
        # the plant moved on, not frozen (the old bug: exactly 0). How far, and which way,
        # is not the drives' business: the torques held through the stall are whatever the
        # cycle before the SIGSTOP computed. Mid-move they may brake (a run rolled 0.49 of
        # 1.1 mm at 25 mm/s), in the deceleration they do (a run reversed by 83 µm at 7
        # mm/s), and Coulomb friction alone (4 N on 8 kg) takes 0.46 mm off 1.1 in 43 ms
        assert abs(after["x_m"] - before["x_m"]) >= 1e-6, (before, after)
        assert before["v_m_s"] < -1e-3  # mid-move, towards 0
    rolled = [f"{(b['x_m'] - a['x_m']) * 1e3:.2f} mm in "
              f"{(a['sim_time_s'] - b['sim_time_s']) * 1e3:.0f} ms" for b, a in stalls]  # fmt: skip
    print(
        f"stalls: {STALLS} x {STALL_S * 1e3:.0f} ms, the cart rolled {rolled}; skipped "
        f"{status['cycle']['skipped'] - skipped0}; settled {true['x_m']:+.2e} m off"
    )
    assert status["fault"] is None and status["settled"], status
    assert abs(true["x_m"]) <= TOLERANCE_M, true
    assert code == 0, err.read_text()[-3000:]


def test_dmcd_run_killed_mid_move_the_drives_take_the_torque_off(
    netns: NetNs,  # noqa: F811 - the fixture
    sim: SimDrives,
    tmp_path: Path,
) -> None:
    daemon, path, err = start_daemon(netns, tmp_path)
    try:
        rpc = Rpc(path)
        try:
            assert rpc.call("status")["result"]["state"] == "holding"
            assert rpc.call("move", position=0.05)["result"]["duration"] > 4.0
            time.sleep(1.5)  # well into the move
            status = rpc.call("status")["result"]
            assert status["state"] == "moving" and 0.0 < status["reference"] < 0.05, status
        finally:
            rpc.close()
        at_kill = sim.state()
        daemon.send_signal(signal.SIGKILL)
        killed = time.time()
        daemon.wait(timeout=10)
        got = sim.until("emcy", 10.0, count=2)
    finally:
        reap(daemon)
    emcys = [e for e in got if e["event"] == "emcy"]
    assert sorted(e["node"] for e in emcys) == [1, 2]
    assert all(e["code"] == EMCY_HEARTBEAT for e in emcys), emcys
    timeout_s = TIMEOUT_MS / 1000
    for e in emcys:
        # the consumer counts from the master's last heartbeat: never before the timeout,
        # and within a few periods after it (the drives' clock ticks by the period)
        assert timeout_s - 0.002 <= e["after_last_master_heartbeat_s"] <= timeout_s + 0.1, e
        # the last frame (a SYNC or RPDO) came up to one heartbeat period after it
        assert (timeout_s - HEARTBEAT_MS / 1000 - 0.002 <= e["after_last_master_frame_s"]
                <= timeout_s + 0.1), e  # fmt: skip
    zeros = [e for e in got if e["event"] == "torque_zero"]  # it may come before an EMCY
    zero = zeros[0] if zeros else sim.until("torque_zero", 10.0)[-1]
    assert all(state != "OPERATION_ENABLED" for state in zero["states"]), zero
    end = sim.state()
    deadline = time.monotonic() + 5.0
    while abs(end["v_m_s"]) > 1e-5 and time.monotonic() < deadline:  # let it come to rest
        time.sleep(0.05)
        end = sim.state()
    delays = ", ".join(f"node {e['node']}: {e['after_last_master_frame_s'] * 1e3:.1f} ms after "
                       f"the last frame, {e['after_last_master_heartbeat_s'] * 1e3:.1f} ms after "
                       "the last heartbeat" for e in emcys)  # fmt: skip
    print(
        f"dmcd run SIGKILLed mid-move: EMCY 0x8130 {delays} (consumer timeout "
        f"{TIMEOUT_MS} ms, heartbeat every {HEARTBEAT_MS} ms); torque zero "
        f"{(zero['wall'] - killed) * 1e3:.0f} ms after the kill; the cart, at "
        f"{at_kill['v_m_s'] * 1e3:.1f} mm/s at the kill, came to rest "
        f"{(end['x_m'] - at_kill['x_m']) * 1e3:.2f} mm further ({err.name})"
    )


def test_udp_multicast_is_refused_where_another_interface_is_up(
    netns: NetNs,  # noqa: F811 - the fixture
    tmp_path: Path,
) -> None:
    """A veth pair up in the namespace: both sides refuse to open the bus, and say why."""
    netns.ip("link", "add", "v0", "type", "veth", "peer", "name", "v1")
    netns.ip("link", "set", "v0", "up")
    sim = subprocess.run(
        netns.command([sys.executable, "-m", "dmcd.cli", "sim-drives", "--channel", GROUP]),
        capture_output=True, text=True, timeout=60, env=env(),
    )  # fmt: skip
    assert sim.returncode != 0 and not sim.stdout
    assert "udp_multicast refused: v0 is up in this network namespace" in sim.stderr
    run = subprocess.run(
        netns.command([sys.executable, "-m", "dmcd.cli", "run", "--socket",
                       str(tmp_path / "dmcd.sock"), *SETS]),
        capture_output=True, text=True, timeout=60, env=env(),
    )  # fmt: skip
    assert run.returncode != 0
    assert "cannot open drives.bus udp_multicast: udp_multicast refused: v0 is up" in run.stderr


BUS_CHECK = """
import time, can
from dmcd.runtime.multicast import open_multicast_bus
a, b = open_multicast_bus({group!r}), open_multicast_bus({group!r})
for i in range(3):
    a.send(can.Message(arbitration_id=0x181 + i, data=bytes([i]), is_extended_id=False))
b.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
time.sleep(0.05)
print([hex(m.arbitration_id) for m in iter(lambda: a.recv(0.0), None)])
print([hex(m.arbitration_id) for m in iter(lambda: b.recv(0.0), None)])
print(a.kernel_filter, isinstance(b.recv(0.0), type(None)))
a.shutdown(); b.shutdown()
"""


def test_a_bus_receives_the_others_frames_not_its_own(netns: NetNs) -> None:  # noqa: F811
    done = subprocess.run(
        netns.command([sys.executable, "-c", BUS_CHECK.format(group=GROUP)]),
        capture_output=True, text=True, timeout=60, env=env(),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "['0x80']"  # a: b's SYNC only
    assert lines[1] == "['0x181', '0x182', '0x183']"  # b: a's frames, in order
    assert lines[2] == "True True"  # the kernel filter is attached; nothing left over


def test_the_channel_of_udp_multicast_is_an_ipv4_multicast_group() -> None:
    from dmcd.config import apply_overrides
    from dmcd.errors import ConfigError
    from dmcd.schema import Config

    with pytest.raises(ConfigError, match=r"drives\.channel must be an IPv4 multicast group"):
        apply_overrides(Config(), ["drives.bus=udp_multicast"])  # the default: can0
    with pytest.raises(ConfigError, match=r"drives\.channel .*got '10\.0\.0\.1'"):
        apply_overrides(Config(), ["drives.bus=udp_multicast", "drives.channel=10.0.0.1"])
    with pytest.raises(ConfigError, match=r"drives\.bus: expected one of"):
        apply_overrides(Config(), ["drives.bus=remote"])  # the websocket relay is gone
    config = apply_overrides(Config(), CROSS)
    assert (config.drives.bus, config.drives.channel) == ("udp_multicast", GROUP)
