"""Retargeting, jog and the speed override, in lockstep (the daemon stepped cycle by cycle).

The logic of issue 12's daemon part, deterministic and fast: a ``move`` while moving
switches at the next cycle from the running reference's exact state; a path that would
leave the soft limits is refused and the running motion carries on; a jog holds its
velocity and ends with the latest planned stop inside the soft limits; ``set_limits``
re-plans a running move; downstream (zones, split, supervisor, settle, ``wait``) sees no
spurious change at a switch. The real-time counterpart is tests/test_daemon_retarget.py.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dmcd.control.cascade import MOVE
from dmcd.runtime.supervisor import STOP, Fault
from dmcd.server import protocol
from dmcd.server.daemon import PLAN_LEAD_S
from dmcd.server.planning import PlannerProcess
from dmcd.server.protocol import Request, RpcError
from dmcd.server.socket_server import DEFERRED, Client
from dmcd.trajectory import Limits, plan_stop
from dmcd.trajectory.extent import trajectory_inside
from dmcd.trajectory.jog import JogReference
from tests.reference_checks import check_continuous
from tests.test_faults import Harness

SOFT = ["daemon.soft_min_m=-0.01", "daemon.soft_max_m=0.1"]
UM = 1e-6


@pytest.fixture
def harness(tmp_path: Path) -> Iterator[Harness]:
    h = Harness(tmp_path, SOFT)  # the cart starts at 0.05 m
    try:
        h.cycles(300)
        assert h.status()["state"] == "holding"
        yield h
    finally:
        h.close()


class Log:
    """Per cycle: (k, x_ref, v_ref, a_ref), the zone, the preload and the state."""

    def __init__(self, h: Harness) -> None:
        self.h = h
        self.ref: list[tuple[int, float, float, float]] = []
        self.zones: list[int] = []
        self.preloads: list[float] = []
        self.errors: list[float] = []

    def cycles(self, n: int) -> None:
        d = self.h.daemon
        for _ in range(n):
            self.h.cycles(1)
            loop = d.axis.loop
            self.ref.append((d.cycle_k, loop.x_ref, loop.v_ref, loop.a_ref))
            self.zones.append(loop.zone)
            self.preloads.append(loop.preload_nm)
            self.errors.append(loop.x_ref - loop.x_meas)
            assert d.axis.runner.report is None, d.axis.runner.report

    def until_settled(self, limit: int) -> None:
        machine = self.h.daemon.machine
        for _ in range(limit):
            self.cycles(1)  # settled is judged after a cycle, not in the window of a move
            # status "settled" is machine.settled_now() (Daemon._build_status): asked of the
            # machine each cycle, of the status itself at the cycle it turns true (building
            # and decoding the whole status every cycle was ~half of this file's time)
            if machine.settled_now():
                assert self.h.status()["settled"]
                return
        raise AssertionError(self.h.status())


def limits_of(h: Harness) -> Limits:
    return h.daemon.config.move.limits()


def settle_at(h: Harness, log: Log, x: float) -> None:
    h.call("move", position=x)
    log.until_settled(20_000)


def test_steps_while_moving_are_retargets_continuous_and_settle_within_3_um(
    harness: Harness,
) -> None:
    """The issue's sequence: 0.05 m, after 1 s 0.02, after 0.6 s 0.09, after 0.3 s 0.085."""
    h = harness
    log = Log(h)
    settle_at(h, log, 0.0)
    log.ref.clear()
    first = h.call("move", position=0.05)
    assert "retargeted" not in first
    log.cycles(1000)
    switches = []
    for x1, after in ((0.02, 600), (0.09, 300), (0.085, 0)):
        t0 = h.daemon.t_s + h.daemon.period
        before = h.daemon.axis.loop.reference
        assert before is not None
        predicted = before.sample(t0 - h.daemon.axis.loop.ref_t0_s)
        result = h.call("move", position=x1)
        assert result["retargeted"] is True and result["to"] == x1
        assert result["start"] == t0 and result["from"] == predicted[0]
        switches.append(len(log.ref))
        log.cycles(1)
        # the first cycle of the new plan is where the old one would have been
        _k, x, v, a = log.ref[-1]
        assert (x, v, a) == predicted[:3]
        assert h.status()["motion"] == "move" and h.status()["target"] == x1
        log.cycles(after)
    log.until_settled(30_000)
    judged, total = check_continuous(log.ref, limits_of(h), h.daemon.period)
    assert judged == total > 3000  # lockstep: every cycle is there
    status = h.status()
    assert status["state"] == "holding" and status["motion"] == "hold"
    assert abs(status["true_position"] - 0.085) <= 3 * UM
    assert abs(status["position"] - 0.085) <= 3 * UM
    # downstream: the gain schedule stays in MOVE while the reference moves (no zone
    # change at a switch), the split shares in step far from the target, no fault
    moving_end = max(switches) + 10
    assert set(log.zones[:moving_end]) == {MOVE}
    for i in switches:
        assert log.preloads[i - 1] == log.preloads[i] == 0.0
        assert abs(log.errors[i] - log.errors[i - 1]) < 5 * UM  # no step in the error
    limit = h.daemon.config.supervisor.min_ferror_m
    assert max(abs(e) for e in log.errors) < limit / 4  # far inside the window


def test_a_retarget_that_would_leave_the_soft_limits_is_refused_and_the_move_arrives(
    harness: Harness,
) -> None:
    h = harness
    log = Log(h)
    settle_at(h, log, 0.02)
    h.call("move", position=0.095)
    log.cycles(2500)  # at speed toward 0.095
    reference, target = h.daemon.axis.loop.reference, h.daemon.axis.loop.target_m
    with pytest.raises(RpcError) as refused:  # a gentle reversal overshoots soft_max
        h.call("move", position=0.03, amax=0.004)
    err = refused.value
    assert err.code == protocol.OUTSIDE_LIMITS
    assert "the path would reach" in err.message and "beyond soft_max 0.1 m" in err.message
    assert err.data["position"] > 0.1 and err.data["limit"] == "soft_max"
    assert h.daemon.axis.loop.reference is reference and h.daemon.axis.loop.target_m == target
    assert h.status()["motion"] == "move"
    log.until_settled(20_000)
    assert abs(h.status()["position"] - 0.095) <= 3 * UM  # the old move arrived
    check_continuous(log.ref, limits_of(h), h.daemon.period)


def test_retarget_from_a_planned_stop_and_from_a_track(harness: Harness) -> None:
    h = harness
    log = Log(h)
    settle_at(h, log, 0.0)
    h.call("move", position=0.095)
    log.cycles(2500)  # at speed: the stop is shorter than the rest of the move
    stop = h.call("stop")
    assert not stop["stopped"] and h.status()["motion"] == "stop"
    log.cycles(200)
    moved = h.call("move", position=0.06)
    assert moved["retargeted"] and h.status()["motion"] == "move"
    assert h.status()["stop_reason"] is None
    log.until_settled(20_000)
    hold = h.status()["target"]
    h.call("track", signal="position", function="sine",
           params={"amplitude": 0.002, "frequency": 0.3, "phase": -1.5707963267948966,
                   "offset": hold + 0.002})  # fmt: skip
    tracked = len(log.ref)  # a sine starts with its acceleration step (the track's own)
    log.cycles(700)
    assert h.status()["motion"] == "track" and h.daemon.axis.track_guard is not None
    moved = h.call("move", position=0.04)
    assert moved["retargeted"]
    assert h.daemon.axis.track_guard is None and h.daemon.axis.track_end_s == float("inf")
    log.until_settled(20_000)
    assert h.status()["motion"] == "hold" and abs(h.status()["position"] - 0.04) <= 3 * UM
    check_continuous(log.ref[:tracked], limits_of(h), h.daemon.period)
    check_continuous(log.ref[tracked + 1 :], limits_of(h), h.daemon.period)


def test_no_retarget_during_a_quick_stop_or_a_fault(harness: Harness) -> None:
    h = harness
    h.call("move", position=0.0)
    h.cycles(1500)
    h.daemon.axis.runner.trip(Fault("following_error", "a test's fault", STOP))
    h.cycles(1)
    assert h.status()["motion"] == "quickstop"
    for method, params in (("move", {"position": 0.03}), ("jog", {"velocity": 0.01})):
        with pytest.raises(RpcError) as refused:
            h.call(method, **params)
        assert refused.value.code == protocol.FAULTED
    # the quick stop's motion itself is never replaced, whoever asks
    with pytest.raises(RpcError) as busy:
        h.daemon.axis.state_at(h.daemon.t_s + h.daemon.period, "move")
    assert busy.value.code == protocol.BUSY


def test_a_jog_holds_its_velocity_then_stops_inside_the_soft_limits_at_the_latest_cycle(
    harness: Harness,
) -> None:
    h = harness
    log = Log(h)
    settle_at(h, log, 0.0)
    with pytest.raises(RpcError) as fast:
        h.call("jog", velocity=0.05)
    assert fast.value.code == protocol.INVALID_PARAMS
    assert "params.velocity must be in [-0.04, 0.04] m/s" in fast.value.message
    jog = h.call("jog", velocity=0.02)
    assert jog["retargeted"] is False and jog["stop_at"] > jog["start"] + jog["ramp"]
    ref = h.daemon.axis.jog
    assert isinstance(ref, JogReference)
    log.cycles(round(jog["ramp"] * 1000) + 100)
    assert h.status()["motion"] == "jog" and h.daemon.axis.loop.v_ref == 0.02
    log.cycles(round((jog["stop_at"] - h.daemon.t_s) * 1000) + 2)
    status = h.status()
    assert status["motion"] == "stop" and status["stop_reason"].startswith("jog: ")
    assert "0.5 mm inside soft_max 0.1 m" in status["stop_reason"]
    log.until_settled(20_000)
    rest = h.status()["position"]
    assert abs(rest - jog["stop_position"]) <= 3 * UM
    # a following-error window inside soft_max, from the latest cycle (20 µm per cycle)
    margin = h.daemon.config.supervisor.min_ferror_m
    assert margin == 0.5e-3 and 0.1 - margin - 20e-6 <= jog["stop_position"] <= 0.1 - margin
    assert h.status()["motion"] == "hold"
    # the latest cycle: a stop one cycle later would rest beyond soft_max
    free = JogReference(ref.transition)
    late = plan_stop(free.sample(ref.stop_at_s + h.daemon.period), limits_of(h))
    assert not trajectory_inside(late, -0.01 + margin, 0.1 - margin)
    check_continuous(log.ref, limits_of(h), h.daemon.period)


def test_a_jog_is_ended_by_stop_by_another_jog_and_by_a_move(harness: Harness) -> None:
    h = harness
    log = Log(h)
    settle_at(h, log, 0.01)
    h.call("jog", velocity=0.015)
    log.cycles(1500)
    again = h.call("jog", velocity=-0.01)  # a reversal: from the running state
    assert again["retargeted"] is True and h.status()["motion"] == "jog"
    log.cycles(1500)
    assert h.daemon.axis.loop.v_ref < 0.0
    stop = h.call("stop")
    assert not stop["stopped"] and h.status()["motion"] == "stop"
    assert h.status()["stop_reason"] == "stop requested"
    log.until_settled(20_000)
    h.call("jog", velocity=0.01)
    log.cycles(800)
    moved = h.call("move", position=0.03)
    assert moved["retargeted"] and h.status()["motion"] == "move" and h.daemon.axis.jog is None
    log.until_settled(20_000)
    assert abs(h.status()["position"] - 0.03) <= 3 * UM
    check_continuous(log.ref, limits_of(h), h.daemon.period)


def test_set_limits_replans_the_running_move_and_is_shown_in_status(harness: Harness) -> None:
    h = harness
    log = Log(h)
    top = limits_of(h)
    assert h.status()["limits"] == {"vmax": 0.04, "amax": 0.02, "jmax": 0.03, "smax": 0.1}
    with pytest.raises(RpcError) as above:
        h.call("set_limits", vmax=0.05)
    assert above.value.code == protocol.INVALID_PARAMS
    assert "move.vmax = 0.04" in above.value.message
    with pytest.raises(RpcError) as negative:
        h.call("set_limits", amax=-1.0)
    assert negative.value.code == protocol.INVALID_PARAMS
    settle_at(h, log, 0.0)
    h.call("move", position=0.09)
    log.cycles(2000)
    assert h.daemon.axis.loop.v_ref > 0.03
    done = h.call("set_limits", vmax=0.01)
    assert done == {"limits": {"vmax": 0.01, "amax": 0.02, "jmax": 0.03, "smax": 0.1},
                    "replanned": "move"}  # fmt: skip
    assert h.status()["limits"]["vmax"] == 0.01 and h.status()["target"] == 0.09
    start = len(log.ref)
    log.until_settled(40_000)
    assert abs(h.status()["position"] - 0.09) <= 3 * UM
    # brought back inside the new vmax, then within it; continuous under the old bounds
    speeds = [abs(v) for _, _, v, _ in log.ref[start:]]
    back = next(i for i, v in enumerate(speeds) if v <= 0.01 * (1 + 1e-9))
    assert max(speeds[back:]) <= 0.01 * (1 + 1e-9)
    check_continuous(log.ref, top, h.daemon.period)
    # a new move under the override, even asking for more: the override caps it
    log.ref.clear()
    h.call("move", position=0.05, vmax=0.04)
    log.until_settled(40_000)
    assert max(abs(v) for _, _, v, _ in log.ref) <= 0.01 * (1 + 1e-9)
    assert h.call("set_limits") == {"limits": {"vmax": 0.04, "amax": 0.02, "jmax": 0.03,
                                               "smax": 0.1}, "replanned": None}  # fmt: skip


def test_set_limits_that_would_send_the_replanned_move_beyond_the_soft_limits_is_refused(
    harness: Harness,
) -> None:
    h = harness
    log = Log(h)
    settle_at(h, log, 0.02)
    h.call("move", position=0.095)
    log.cycles(2500)
    reference = h.daemon.axis.loop.reference
    with pytest.raises(RpcError) as refused:
        h.call("set_limits", amax=0.002)  # braking that gently overshoots soft_max
    assert refused.value.code == protocol.OUTSIDE_LIMITS
    assert h.daemon.axis.loop.reference is reference and h.status()["limits"]["amax"] == 0.02


def _socket_client(h: Harness) -> socket.socket:
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.connect(h.daemon.socket_path)
    client.setblocking(False)
    h.cycles(2)  # accepted
    return client


def _answers(client: socket.socket) -> list[dict[str, Any]]:
    try:
        data = client.recv(1 << 20)
    except BlockingIOError:
        return []
    return [json.loads(line) for line in data.splitlines() if line]


def _send(client: socket.socket, rid: int, method: str, **params: Any) -> None:
    client.sendall(json.dumps({"jsonrpc": "2.0", "id": rid, "method": method,
                               "params": params}).encode() + b"\n")  # fmt: skip


def test_wait_settled_answers_on_the_new_target_not_the_old_one(harness: Harness) -> None:
    h = harness
    log = Log(h)
    settle_at(h, log, 0.0)
    client = _socket_client(h)
    try:
        h.call("move", position=0.004)
        _send(client, 1, "wait", until="settled", timeout=60)
        for _ in range(200):  # a window the cycle ate is served within 50 cycles
            log.cycles(1)
            if h.daemon.waiters:
                break
        assert h.daemon.waiters and h.daemon.axis.moving
        # just before the old move ends: retarget; the settle timer starts over
        end = h.daemon.axis.loop.ref_end_s
        log.cycles(round((end - h.daemon.t_s) * 1000) - 5)
        h.call("move", position=0.012)
        assert h.daemon.axis.settled_since is None
        answers: list[dict[str, Any]] = []
        for _ in range(20_000):
            log.cycles(1)
            answers += _answers(client)
            if answers:
                break
        (answer,) = answers
        assert answer["id"] == 1 and abs(answer["result"]["position"] - 0.012) <= 3 * UM
        assert answer["result"]["target"] == 0.012
    finally:
        client.close()


def test_a_plan_from_the_planner_process_switches_at_its_predicted_cycle(
    harness: Harness,
) -> None:
    """The real daemon's path: a move over the socket while moving is planned by the
    planner process for the state PLAN_LEAD_S ahead and switched in at that cycle (planned
    again when the answer comes too late: here the cycles run faster than real time)."""
    h = harness
    log = Log(h)
    settle_at(h, log, 0.0)
    h.daemon.planner = PlannerProcess()
    client = _socket_client(h)
    try:
        h.call("move", position=0.05)
        log.cycles(1000)
        _send(client, 7, "move", position=0.02)
        answers: list[dict[str, Any]] = []
        switches: list[float] = []
        for _ in range(20_000):  # bounded: a late answer costs PLAN_LEAD_S of cycles
            log.cycles(1)
            if h.daemon.jobs:
                switches.append(h.daemon.jobs[0].t_switch)
            answers += _answers(client)
            if answers:
                break
            time.sleep(0.0002)  # a little real time for the worker, as the cycle leaves it
        (answer,) = answers
        result = answer["result"]
        assert result["retargeted"] and result["to"] == 0.02
        assert result["start"] == switches[-1]  # switched at the cycle it was planned for
        assert h.daemon.axis.loop.ref_t0_s == switches[-1] and not h.daemon.jobs
        lead = round(PLAN_LEAD_S / h.daemon.period)
        assert round(switches[0] / h.daemon.period) >= log.ref[0][0] + 1000 + lead - 1
        server = h.status()["server"]
        assert server["plans_offloaded"] == 1 and server["plan_reissues"] == len(set(switches)) - 1
        log.until_settled(20_000)
        assert abs(h.status()["position"] - 0.02) <= 3 * UM
        check_continuous(log.ref, limits_of(h), h.daemon.period)
        # a refusal travels back the same way: -32001 naming the excursion, nothing changed
        h.call("move", position=0.095)
        log.cycles(2500)
        reference = h.daemon.axis.loop.reference
        _send(client, 8, "move", position=0.03, amax=0.004)
        answers = []
        for _ in range(20_000):
            log.cycles(1)
            answers += _answers(client)
            if answers:
                break
            time.sleep(0.0002)
        (refused,) = answers
        assert refused["error"]["code"] == protocol.OUTSIDE_LIMITS
        assert "beyond soft_max 0.1 m" in refused["error"]["message"]
        assert h.daemon.axis.loop.reference is reference
        # the latest command wins: a stop sent after a retarget, before its switch
        log.until_settled(20_000)
        h.call("move", position=0.0)
        # early in the move, where a stop is clearly shorter than the rest of it (at 2 s
        # the two were within a cycle: the stop then leaves the move running, by design)
        log.cycles(800)
        # straight to dispatch, as the server would call it: no wait for the socket's turn
        ours, theirs = socket.socketpair()
        ours.setblocking(False)
        asker = Client(ours)
        h.daemon.server.clients.append(asker)
        request = Request(9, "move", {"position": 0.05}, False)
        assert h.daemon.dispatch(asker, request) is DEFERRED and h.daemon.jobs
        stop = h.call("stop")
        assert not stop["stopped"] and stop["position"] > 0.0, stop  # a stop took over
        theirs.setblocking(False)
        answers = []
        for _ in range(20_000):  # the answer is flushed to the socket after its cycle
            log.cycles(1)
            answers += _answers(theirs)
            if answers:
                break
        theirs.close()
        (superseded,) = answers
        assert "error" in superseded, (superseded, stop)
        assert superseded["error"]["code"] == protocol.BUSY
        assert "not applied" in superseded["error"]["message"]
        assert h.status()["motion"] == "stop" and h.status()["target"] == stop["position"]
        log.until_settled(20_000)
        check_continuous(log.ref, limits_of(h), h.daemon.period)
    finally:
        client.close()
        planner = h.daemon.planner
        h.daemon.planner = None
        if planner is not None:
            planner.close()
