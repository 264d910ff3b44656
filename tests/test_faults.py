"""Fault injection on the simulated drives, against the daemon stepped in lockstep.

The daemon (``dmcd.server.daemon.Daemon``) runs its real cycle, supervisor and fault
reactions over the in-process virtual bus with the simulated EPOS3 drives; the clock is a
LockstepClock, so every figure is a count of cycles and every run is repeatable. Methods
are called through the daemon's own dispatch, as the socket would.

For each fault: detected within a stated number of cycles, the torque zero (or a planned
quick stop), the right cause reported, ``reset`` recovering once the cause is gone, and
the daemon never raising.
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from dmcd.config import apply_overrides
from dmcd.drives import cia402
from dmcd.runtime.backends import open_backend
from dmcd.runtime.clock import LockstepClock
from dmcd.runtime.recorder import read_recording
from dmcd.schema import Config
from dmcd.server import protocol
from dmcd.server.daemon import POST_FAULT_S, Daemon
from dmcd.server.protocol import Encoded, Request, RpcError
from dmcd.sim import SimulatedCart


class Harness:
    """A daemon stepped cycle by cycle; ``call`` runs a JSON-RPC method as the socket would."""

    def __init__(self, tmp_path: Path, overrides: list[str]) -> None:
        self.state_dir = tmp_path / "state"
        config = apply_overrides(
            Config(), ["daemon.fifo_priority=0", f"daemon.state_dir={self.state_dir}", *overrides]
        )
        self.daemon = Daemon(config, str(tmp_path / "dmcd.sock"))
        self.daemon.backend = open_backend(config, 0.05)
        self.clock = LockstepClock(config.period_s)
        self.daemon.build(self.clock)
        self.clock.start()
        assert self.daemon.backend.sim is not None
        self.sim: SimulatedCart = self.daemon.backend.sim
        self.next_id = 0

    def cycles(self, n: int) -> None:
        for _ in range(n):  # the recorder writes in 0.3 ms of (real) spare time per cycle
            self.daemon.step(self.clock.wait_next(), time.monotonic_ns() + 300_000)

    def until(self, what: Any, limit: int) -> int:
        """Cycles until ``what()`` holds (at most ``limit``; fails beyond)."""
        for k in range(limit + 1):
            if what():
                return k
            self.cycles(1)
        raise AssertionError(f"not within {limit} cycles: {self.status()}")

    def call(self, method: str, **params: Any) -> Any:
        self.next_id += 1
        return self.daemon.dispatch(None, Request(self.next_id, method, params, False))  # type: ignore[arg-type]

    def status(self) -> dict[str, Any]:
        encoded = self.call("status")  # encoded once per cycle, as the socket sends it
        assert isinstance(encoded, Encoded)
        result: dict[str, Any] = json.loads(encoded.json)
        return result

    def torques_nm(self) -> list[float]:
        return [d.torque_nm for d in self.sim.drives]

    def recording(self, kind_words: str) -> dict[str, Any]:
        """The flight recording of the fault: written within 2 s of cycles, header parsed."""

        def found() -> dict[str, Any] | None:
            for rec in self.call("faults")["recordings"]:
                if kind_words in rec["cause"]:
                    return dict(rec)
            return None

        deadline = time.monotonic() + 10.0  # its fsync runs on a thread: wall-clock bound
        while (rec := found()) is None:
            assert time.monotonic() < deadline, self.call("faults")
            self.cycles(10)
            # the 0.3 ms of spare time per cycle is gone before the recorder's turn when the
            # host is loaded (the cycle itself takes longer): give it 2 ms per poll too
            self.daemon.recorder.step(time.monotonic_ns() + 2_000_000)
            time.sleep(0.002)
        header, columns, rows = read_recording(self.state_dir / rec["file"])
        assert columns[0] == "t" and header["trigger"] == "fault"
        fault_t = float(header["t"])  # the cycle the daemon reacted in
        assert rows[0][0] <= fault_t - 0.25  # what led to it ...
        after_s = rows[-1][0] - fault_t  # ... and the README's half second of the reaction
        assert POST_FAULT_S == 0.5 and abs(after_s - POST_FAULT_S) <= 1.5e-3, after_s
        assert len(rows) == round((rows[-1][0] - rows[0][0]) / 1e-3) + 1  # every cycle
        return rec

    def close(self) -> None:
        self.daemon.recorder.drain(5.0)
        self.daemon.recorder.close()
        self.daemon.server.close()
        self.daemon.backend.close()


@pytest.fixture
def harness(tmp_path: Path) -> Iterator[Harness]:
    h = Harness(tmp_path, [])
    try:
        h.cycles(300)  # enabled and holding
        assert h.status()["state"] == "holding"
        yield h
    finally:
        h.close()


def moving(h: Harness, to: float = 0.1) -> None:
    """A move under way: 1.5 s into the 5 cm move, at about 20 mm/s."""
    h.call("move", position=to)
    h.cycles(1500)
    assert h.status()["state"] == "moving"


def recover(h: Harness) -> None:
    """reset, enable, hold: the fault is gone and the cart is controlled again."""
    cleared = h.call("reset")
    assert cleared["cleared"] is not None
    h.cycles(50)
    assert h.status()["state"] == "disabled", h.status()
    h.call("enable")
    h.until(lambda: h.status()["state"] == "holding", 200)
    h.cycles(500)
    status = h.status()
    assert status["state"] == "holding" and status["fault"] is None
    assert abs(status["position"] - status["target"]) < 1e-5


def detected(k: int, h: Harness) -> None:
    """The figure for the README's reliability table (``pytest -s`` shows it)."""
    d = h.status()["fault_detail"]
    print(f"\nFAULT {d['kind']}: detected {k} cycles after the injection, reaction "
          f"{d['reaction']}: {d['cause']}")  # fmt: skip


def faulted(h: Harness, kind: str) -> dict[str, Any]:
    """Right after detection: the fault's kind, and its reaction under way at once."""
    status = h.status()
    assert status["state"] == "faulted", status
    detail: dict[str, Any] = status["fault_detail"]
    assert detail["kind"] == kind, detail
    if kind == "bus":  # nothing gets through: the drives' heartbeat consumers react
        limit = Config().drives.heartbeat_timeout_ms + 100  # ms = cycles at 1 kHz
        k = h.until(lambda: h.torques_nm() == [0.0, 0.0], limit)
        print(f"bus-off: the drives took the torque off themselves after {k} cycles")
        detail = {**detail, "drives_off_after_cycles": k}
    elif detail["reaction"] == "off":
        h.cycles(2)  # the next RPDOs carry zero, applied at the next SYNC
        assert h.torques_nm() == [0.0, 0.0]
        h.cycles(5)  # the CiA 402 walk down: disable voltage
        assert all(d.state != cia402.State.OPERATION_ENABLED for d in h.sim.drives)
    else:
        assert status["motion"] in ("quickstop", "hold"), status
        if status["motion"] == "quickstop":
            assert all(d.state == cia402.State.OPERATION_ENABLED for d in h.sim.drives)
            h.until(lambda: h.status()["motion"] == "hold", 10_000)
        h.cycles(5)
        assert all(d.state != cia402.State.OPERATION_ENABLED for d in h.sim.drives)
        assert h.torques_nm() == [0.0, 0.0]
    return detail


def test_dropped_tpdos_take_the_torque_off_after_three_cycles(harness: Harness) -> None:
    h = harness
    moving(h)
    drive = h.sim.drives[0]
    drive.faults.drop_tpdos = 10**9  # the drive keeps answering nothing
    k = h.until(lambda: h.status()["state"] == "faulted", 10)
    detected(k, h)
    assert k == 3  # the README's table: three missed cycles, the fault in the third
    detail = faulted(h, "feedback_missing")
    assert detail["cause"] == "feedback missing in 3 cycles in a row"
    h.recording("feedback missing")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    assert all(d.state != cia402.State.OPERATION_ENABLED for d in h.sim.drives)
    with pytest.raises(RpcError, match="faulted"):
        h.call("move", position=0.0)
    drive.faults.drop_tpdos = 0  # the cause is gone
    recover(h)


def test_both_encoders_frozen_are_stale_feedback(harness: Harness) -> None:
    h = harness
    moving(h)
    for drive in h.sim.drives:
        drive.faults.freeze_encoder = True
    k = h.until(lambda: h.status()["state"] == "faulted", 100)
    detected(k, h)
    # the README's table: the frozen counts trip first, at their threshold, torque off
    assert k == Config().supervisor.frozen_cycles == 20
    detail = h.status()["fault_detail"]
    assert detail["kind"] == "encoder_frozen" and detail["reaction"] == "off", detail
    assert detail["cause"].startswith("encoder a unchanged for 20 cycles while the reference")
    h.cycles(2)
    assert h.torques_nm() == [0.0, 0.0]
    # dead feedback: the controller pushes until the frozen counts trip (20 cycles at
    # >= 5 mm/s reference speed); the cart has sped up from 20 to ~100 mm/s by then
    assert abs(h.sim.cart.v_m_s) < 0.15
    h.recording("")
    for drive in h.sim.drives:
        drive.faults.freeze_encoder = False
    recover(h)


def test_a_frozen_encoder_is_stale_feedback(harness: Harness) -> None:
    h = harness
    moving(h)
    h.sim.drives[1].faults.freeze_encoder = True
    # the other motor moves on, but the frozen count trips before the disagreement
    k = h.until(lambda: h.status()["state"] == "faulted", 150)
    detected(k, h)
    assert k == Config().supervisor.frozen_cycles == 20  # the README's table
    detail = h.status()["fault_detail"]
    assert detail["kind"] == "encoder_frozen" and detail["reaction"] == "off", detail
    assert detail["cause"] == (
        "encoder b unchanged for 20 cycles while the reference moves at 0.02049 m/s"
        " (stale feedback)"
    )
    h.recording("encoder")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    h.sim.drives[1].faults.freeze_encoder = False
    recover(h)


def test_an_encoder_jump_is_garbage_feedback(harness: Harness) -> None:
    h = harness
    h.sim.drives[0].jump_encoder(4096)  # half a motor turn lost at once
    k = h.until(lambda: h.status()["state"] == "faulted", 3)
    detected(k, h)
    assert k == 1  # the README's table
    detail = faulted(h, "encoder_jump")
    # the jump plus each motor's own step that cycle: the standstill hold's dither sweeps
    # each encoder by at most a count a cycle (one count over half its 8-cycle period)
    assert re.match(r"an encoder jumped by \(409[5-7], -?[01]\) counts in 1 cycle\(s\)",
                    detail["cause"]), detail["cause"]  # fmt: skip
    assert detail["reaction"] == "off"
    h.recording("jumped")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    # the offset stays (a real jump does not undo itself); reset re-reads the position
    recover(h)


def test_a_drive_fault_with_emcy_takes_the_torque_off(harness: Harness) -> None:
    h = harness
    moving(h)
    h.sim.drives[1].raise_fault(0x2310)  # overcurrent
    k = h.until(lambda: h.status()["state"] == "faulted", 3)
    detected(k, h)
    assert k == 1  # the README's table
    detail = faulted(h, "emcy")
    assert detail["cause"] == "node 2: EMCY 0x2310 (error register 0x03)"
    h.recording("EMCY 0x2310")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    recover(h)  # fault reset: the simulated drive clears its error


def test_following_error_beyond_the_limit_is_a_planned_quick_stop(harness: Harness) -> None:
    h = harness
    moving(h)
    # the cart jams: friction far beyond what the motors can give (2 x 250 N)
    free = h.sim.cart.params
    h.sim.cart.params = replace(free, coulomb_n=5e3, static_n=5e3)
    k = h.until(lambda: h.status()["state"] == "faulted", 200)
    detected(k, h)
    assert k == 70  # the README's table
    detail = faulted(h, "following_error")  # a quick stop first ...
    assert detail["reaction"] == "stop"
    assert detail["cause"] == "following error 1.308 mm beyond 1.300 mm at 21.32 mm/s"
    # ... which the jammed cart cannot follow either: twice the limit → torque off
    final = h.status()["fault_detail"]
    assert final["reaction"] == "off" and final["cause"].startswith(
        "during the quick stop: following error"
    )
    print(f"jam: escalated to torque off {final['cycle'] - detail['cycle']} cycles later")
    assert final["cycle"] - detail["cycle"] == 62  # the README's table
    h.recording("during the quick stop")
    first = [r for r in h.call("faults")["recordings"] if r["cause"] == detail["cause"]]
    assert len(first) == 1  # the first fault's recording is kept, cut at the escalation
    h.sim.cart.params = free
    h.until(lambda: h.status()["motion"] == "hold", 5000)
    h.cycles(5)
    assert all(d.state != cia402.State.OPERATION_ENABLED for d in h.sim.drives)
    recover(h)


def test_a_non_finite_value_in_the_core_takes_the_torque_off(harness: Harness) -> None:
    h = harness
    h.daemon.axis.loop.offset_m = math.nan  # as a corrupted state would
    k = h.until(lambda: h.status()["state"] == "faulted", 2)
    detected(k, h)
    assert k == 1  # the README's table
    assert faulted(h, "non_finite")["cause"].startswith("a non-finite value in the core: ")
    h.recording("non-finite")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    h.daemon.axis.loop.offset_m = 0.0
    recover(h)


def test_a_lost_drive_heartbeat_is_seen_and_ends_in_torque_off(harness: Harness) -> None:
    h = harness
    moving(h)
    h.sim.drives[0].faults.mute_heartbeat = True
    # producer every 100 ms, lost after 2.5 periods: 250 ms (+ the last beat's phase)
    k = h.until(lambda: h.status()["state"] == "faulted", 400)
    detected(k, h)
    assert k == 245  # the README's table: 250 ms after the last beat, 5 ms after the mute
    detail = faulted(h, "heartbeat")
    assert detail["cause"] == "node 1: heartbeat lost (none for 251 ms)"
    h.recording("heartbeat lost")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    h.sim.drives[0].faults.mute_heartbeat = False
    recover(h)


def test_bus_off_takes_the_torque_off_and_reset_sets_the_drives_up_again(
    harness: Harness,
) -> None:
    h = harness
    moving(h)
    h.sim.bus_off()
    k = h.until(lambda: h.status()["state"] == "faulted", 3)
    detected(k, h)
    assert k == 1  # the README's table
    detail = faulted(h, "bus")
    assert detail["cause"] == "CAN bus-off (error frame from the controller)"
    assert detail["drives_off_after_cycles"] == 994  # the README's table
    h.recording("bus-off")
    h.cycles(1000)  # dead bus: the drives' heartbeat consumers apply 0x6007 by themselves
    assert all(d.torque_nm == 0.0 for d in h.sim.drives)
    h.sim.bus_on()
    recover(h)  # NMT reset communication + the SDO set-up again, then enable


def test_a_drive_reboot_mid_run_is_a_fault_and_reset_sets_it_up_again(harness: Harness) -> None:
    h = harness
    moving(h)
    h.sim.drives[1].reboot()
    k = h.until(lambda: h.status()["state"] == "faulted", 3)
    detected(k, h)
    assert k == 1  # the README's table
    detail = faulted(h, "reboot")
    assert detail["cause"] == "node 2: rebooted (boot-up frame)"
    h.recording("rebooted")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    assert h.status()["homed"] is False  # from the boot-up frame on, not only after reset
    with pytest.raises(RpcError, match="reset first"):
        h.call("set_position", position=0.0)  # against counts that cannot be trusted yet
    recover(h)  # its PDO mapping and heartbeat set-up are gone: set up again over SDO
    # its encoder restarted from 0: the coordinate is lost until the operator declares it
    assert h.status()["homed"] is False
    with pytest.raises(RpcError, match="not homed") as refused:
        h.call("move", position=0.0)
    assert refused.value.code == protocol.NOT_HOMED
    with pytest.raises(RpcError, match="not homed"):
        h.call("track", signal="position", function="sine",
               params={"amplitude": 1e-3, "frequency": 0.5})  # fmt: skip
    h.call("stop")  # stopping needs no coordinate
    assert h.call("set_position", position=0.01) == {"position": 0.01, "homed": True}
    assert h.status()["homed"] is True
    assert h.call("move", position=0.012)["to"] == 0.012
    h.until(lambda: h.status()["settled"], 3000)


def test_tpdos_delayed_past_the_deadline_are_late_never_fresh(harness: Harness) -> None:
    h = harness
    moving(h)
    h.sim.drives[0].faults.delay_tpdo_syncs = 1  # every answer comes a cycle late
    k = h.until(lambda: h.status()["state"] == "faulted", 10)
    detected(k, h)
    assert k == 3  # the README's table
    detail = faulted(h, "feedback_missing")
    assert detail["cause"] == "feedback missing in 3 cycles in a row"
    assert h.status()["bus_anomalies"].get("late_tpdo", 0) >= 2
    h.recording("feedback missing")
    h.cycles(3)
    assert h.torques_nm() == [0.0, 0.0]
    h.sim.drives[0].faults.delay_tpdo_syncs = 0
    recover(h)
    assert detail["reaction"] == "off"


def test_a_fault_during_the_quick_stop_takes_the_torque_off(harness: Harness) -> None:
    h = harness
    moving(h)
    free = h.sim.cart.params
    h.sim.cart.params = replace(free, coulomb_n=5e3, static_n=5e3)  # jammed
    h.until(lambda: h.status()["state"] == "faulted", 200)
    assert h.status()["motion"] == "quickstop"
    h.sim.drives[0].jump_encoder(100_000)  # garbage while stopping
    k = h.until(lambda: h.status()["fault_detail"]["reaction"] == "off", 3)
    assert k == 1  # the README's table
    detail = h.status()["fault_detail"]
    assert detail["kind"] == "encoder_jump" and detail["cause"].startswith("during the quick")
    h.cycles(2)
    assert h.torques_nm() == [0.0, 0.0]
    h.sim.cart.params = free


def test_reset_while_the_cause_persists_faults_again(harness: Harness) -> None:
    h = harness
    h.sim.drives[0].faults.drop_tpdos = 10**9
    h.until(lambda: h.status()["state"] == "faulted", 10)
    h.call("reset")
    h.until(lambda: h.status()["state"] == "faulted", 10)
    assert h.status()["fault_detail"]["kind"] == "feedback_missing"
    h.sim.drives[0].faults.drop_tpdos = 0
    recover(h)


def test_reset_and_enable_in_one_breath_hold_where_the_cart_is(harness: Harness) -> None:
    h = harness
    h.sim.drives[1].raise_fault(0x2310)
    h.until(lambda: h.status()["state"] == "faulted", 3)
    h.cycles(10)
    where = h.sim.cart.x_m
    h.call("reset")
    h.call("enable")  # in the same service window: no measurement since the reset yet
    h.until(lambda: h.status()["state"] == "holding", 300)
    h.cycles(300)
    status = h.status()
    assert status["state"] == "holding" and abs(status["target"] - where) < 1e-4, status
    assert abs(h.sim.cart.x_m - where) < 1e-4


def test_set_position_right_after_a_reboot_and_reset_declares_the_fresh_counts(
    harness: Harness,
) -> None:
    """reset, set_position, enable in one breath: the declared coordinate applies to the
    first counts measured after the reset (the rebooted encoder's), not the stale ones."""
    h = harness
    moving(h)
    h.sim.drives[1].reboot()  # its encoder restarts from 0: the old counts are 3 cm off
    h.until(lambda: h.status()["state"] == "faulted", 3)
    h.cycles(20)
    h.call("reset")
    assert h.call("set_position", position=0.01)["homed"] is True
    h.call("enable")
    h.until(lambda: h.status()["state"] == "holding", 300)
    h.cycles(300)
    status = h.status()
    moved = h.sim.cart.x_m - status["true_position"]  # 0: the same simulated cart
    assert moved == 0.0 and abs(status["position"] - 0.01) < 1e-4, status
    assert status["homed"] is True and abs(status["target"] - 0.01) < 1e-4
    before = h.sim.cart.x_m
    h.call("move", position=0.012)
    h.until(lambda: h.status()["settled"], 3000)
    assert abs((h.sim.cart.x_m - before) - 0.002) < 2e-5  # 2 mm on the cart, as declared


def test_a_reboot_hidden_by_a_bus_off_still_loses_the_homing(harness: Harness) -> None:
    """A drive that reboots while the bus is off sends its boot-up frame into the void:
    after any set-up again, the encoders' continuity is not proven, so not homed."""
    h = harness
    moving(h)
    h.sim.bus_off()
    h.until(lambda: h.status()["state"] == "faulted", 3)
    h.sim.drives[1].reboot()
    h.cycles(50)
    h.sim.bus_on()
    result = h.call("reset")
    assert any("not homed" in note for note in result["notes"]), result
    h.cycles(50)
    h.call("enable")
    h.until(lambda: h.status()["state"] == "holding", 300)
    assert h.status()["homed"] is False
    with pytest.raises(RpcError, match="not homed"):
        h.call("move", position=0.09)


def test_reset_without_a_fault_does_nothing_and_not_mid_quick_stop(harness: Harness) -> None:
    h = harness
    moving(h)
    assert h.call("reset")["cleared"] is None
    assert h.status()["state"] == "moving"  # not disabled mid-move
    free = h.sim.cart.params
    h.sim.cart.params = replace(free, coulomb_n=5e3, static_n=5e3)
    h.until(lambda: h.status()["state"] == "faulted", 200)
    with pytest.raises(RpcError, match="quick stop"):
        h.call("reset")
    h.sim.cart.params = free


def test_a_slow_reboot_after_missing_feedback_still_sets_the_drive_up(
    harness: Harness,
) -> None:
    h = harness
    moving(h)
    h.sim.drives[1].faults.drop_tpdos = 10**9  # silent first, as a rebooting EPOS is
    h.until(lambda: h.status()["state"] == "faulted", 10)
    assert h.status()["fault_detail"]["kind"] == "feedback_missing"
    h.cycles(100)
    h.sim.drives[1].faults.drop_tpdos = 0
    h.sim.drives[1].reboot()  # then its boot-up
    h.cycles(5)
    result = h.call("reset")
    assert any("node 2 rebooted" in note for note in result["notes"]), result
    h.cycles(50)
    h.call("enable")
    h.until(lambda: h.status()["state"] == "holding", 300)
    h.cycles(300)
    assert h.status()["state"] == "holding"


def test_a_crashing_command_server_leaves_the_cycle_and_the_recorder_running(
    harness: Harness,
) -> None:
    h = harness

    def broken(deadline_ns: int) -> None:
        raise RuntimeError("a bug in the command server")

    served = h.daemon.server.service
    h.daemon.server.service = broken  # type: ignore[method-assign]
    h.sim.drives[0].raise_fault(0x2310)
    h.cycles(600)  # the fault is handled and its recording written without the server
    h.daemon.server.service = served  # type: ignore[method-assign]
    assert h.daemon.server_errors == 600
    faulted(h, "emcy")
    h.recording("EMCY 0x2310")
    recover(h)


def test_a_real_cart_starts_not_homed_and_moves_after_set_position(tmp_path: Path) -> None:
    """config/cart.yaml's homed_at_start: false (incremental encoders start from 0 where
    the cart stands): enabled and holding, but no move until set_position."""
    h = Harness(tmp_path, ["daemon.homed_at_start=false"])
    try:
        h.cycles(300)
        status = h.status()
        assert status["state"] == "holding" and status["homed"] is False
        with pytest.raises(RpcError, match="set_position at your reference mark"):
            h.call("move", position=0.001)
        h.call("set_position", position=0.25)
        h.cycles(1)
        assert abs(h.status()["position"] - 0.25) < 1e-9  # the declared place, exactly
        h.cycles(4)
        # then the instant reading of a cart that stands still: the standstill hold's dither
        # sweeps each encoder by a count (0.77 µm on the mean) and the held force's
        # deflection moves with it
        assert abs(h.status()["position"] - 0.25) < 2e-6
        assert h.call("move", position=0.251)["to"] == 0.251
        h.until(lambda: h.status()["settled"], 3000)
    finally:
        h.close()


def test_set_position_while_disabled_takes_no_wound_up_force_into_the_coordinate(
    tmp_path: Path,
) -> None:
    """Disable, push the cart to the mark, set_position, enable: a homing by hand. The loop
    keeps stepping while disabled and its integrator winds up towards the force limit
    (hundreds of N: c·F ~ 0.2 mm), acting on nothing; none of it may go into the declared
    coordinate (232 µm did). What is left is the motors' float in their backlash with the
    torque off (their mean off the cart by up to half a gap, 0.1 mm here): declared while
    holding, the coordinate is good to the micrometre (the not-homed test above)."""
    h = Harness(tmp_path, [])
    try:
        h.cycles(300)
        h.call("disable")
        h.cycles(4000)
        assert abs(h.daemon.axis.loop.force_n) > 100.0  # wound up meanwhile
        h.call("set_position", position=0.01)
        x_true = h.sim.cart.x_m
        h.call("enable")  # in the same pause: the hold is the declared place, not x_meas
        h.until(lambda: h.status()["state"] == "holding", 500)
        h.cycles(500)
        status = h.status()
        moved = h.sim.cart.x_m - x_true
        off = status["position"] - 0.01 - moved
        print(f"declared with the torque off: the coordinate {off * 1e6:+.1f} µm off")
        assert abs(off) < 0.1e-3 and abs(moved) < 0.1e-3, (off, moved)  # not 0.5 mm chased
        assert status["state"] == "holding", status
    finally:
        h.close()


def test_the_shipped_cart_config_starts_not_homed() -> None:
    from dmcd.config import load_yaml

    for name in ("cart.yaml", "cart-can.yaml"):  # the EtherCAT cart and the CAN one
        cart = Path(__file__).resolve().parents[1] / "config" / name
        assert load_yaml(Config, cart).daemon.homed_at_start is False, name
    assert Config().daemon.homed_at_start is True  # the embedded simulator knows
