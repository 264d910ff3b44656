"""Time that skips: host stalls (skipped deadlines) in lockstep, block by block and whole.

A real-time clock that overran skips deadlines: cycle k's time t = k·T jumps by the
skipped periods. The core covers the time that passed (observer over n·T, PI trapezoid
over the gap, D over the gap; split and schedule have no memory of time), and the
simulated drives and plant advance by it under the last torques, as real drives do.
``SkippingClock`` injects the stalls in simulated time: every figure here is repeatable.
The figures before the fix and the cost are in ``bench/bench_stall.py``.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from dmcd.config import apply_overrides
from dmcd.control.loop import ControlLoop
from dmcd.control.observer import Observer, ObserverConfig
from dmcd.control.pid import Pid
from dmcd.drives.direct import DirectDrives
from dmcd.plant import CartParams
from dmcd.runtime.backends import open_backend
from dmcd.runtime.clock import RealTimeClock, SkippingClock
from dmcd.runtime.simulate import build_loop
from dmcd.schema import Config
from dmcd.server.daemon import Daemon
from dmcd.sim.cart import WALL_CLOCK
from tests.test_faults import Harness, faulted, recover
from tests.test_sim_drive import MASTER_ID, PERIOD_S, RPDO1, X0_M, RawMaster, _emcy_codes, _state

FAST = ["move.vmax=0.2", "move.amax=2", "move.jmax=50", "move.smax=2000"]

# -- the clock ------------------------------------------------------------------------------


def test_the_skipping_clock_jumps_k_and_reports_the_skipped_deadlines() -> None:
    clock = SkippingClock(0.001, {3: 5})
    clock.start()
    got = [clock.wait_next() for _ in range(5)]
    assert [(c.k, c.skipped, c.deadline_ns) for c in got] == [
        (0, 0, 0), (1, 0, 1_000_000), (2, 0, 2_000_000), (8, 5, 8_000_000), (9, 0, 9_000_000),
    ]  # fmt: skip
    clock.skip_next(2)
    c = clock.wait_next()
    assert (c.k, c.skipped, c.jitter_ns) == (12, 2, 0)
    assert clock.time_s(c.k) == 12 * 0.001 and clock.now_ns() == 12_000_000
    for bad in ({-1: 1}, {1: 0}, {1: 1.5}):
        with pytest.raises(ValueError, match="skips"):
            SkippingClock(0.001, bad)  # type: ignore[arg-type]


# -- the blocks -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["difference", "abg", "kalman"])
def test_the_observer_over_a_gap_estimates_the_velocity_of_the_gap(kind: str) -> None:
    """A ramp at 0.2 m/s measured exactly, then one measurement 60 periods later: the
    estimate stays on 0.2 m/s; taken as one period it is tens of times off."""
    v = 0.2
    cfg = ObserverConfig(kind=kind)  # type: ignore[arg-type]
    right, naive = Observer(cfg, PERIOD_S), Observer(cfg, PERIOD_S)
    for obs in (right, naive):
        obs.reset(0.0, v)
        for k in range(1, 500):
            obs.update(v * k * PERIOD_S)
    x = v * (499 + 60) * PERIOD_S
    right.elapse(60)
    _, v_right, a_right = right.update(x)
    right.elapse(1)
    _, v_naive, _ = naive.update(x)
    assert abs(v_right - v) < 1e-9 and abs(a_right) < 1e-6, (v_right, a_right)
    assert abs(v_naive - v) > 0.5  # what the core did before: the gap read as one period
    # elapse(1) restores the one-period coefficients exactly
    fresh = Observer(cfg, PERIOD_S)
    coefficients = ("_h", "_inv_h", "_h2", "_h3", "_alpha", "_g0", "_g1", "_g2", "_g3")
    assert [getattr(right, c) for c in coefficients] == [getattr(fresh, c) for c in coefficients]


def test_the_pid_integrates_a_gap_by_the_trapezoid_and_differentiates_its_mean_slope() -> None:
    pid = Pid(PERIOD_S)
    pid.update(1.0, kp=0.0, ki=100.0, kd=2.0, n=50.0)
    i0, d0 = pid.i_term, pid.d_term
    assert i0 == 100.0 * PERIOD_S * 1.0  # the one-period rule: backward rectangle
    pid.dt_s = 20 * PERIOD_S
    pid.update(3.0, kp=0.0, ki=100.0, kd=2.0, n=50.0)
    assert pid.i_term == pytest.approx(i0 + 100.0 * 20 * PERIOD_S * 2.0, rel=1e-12)
    assert pid.d_term == pytest.approx((d0 + 2.0 * 50.0 * 2.0) / (1.0 + 50.0 * 20 * PERIOD_S))


def test_the_loop_covers_the_periods_since_its_last_step_then_one_again() -> None:
    loop = build_loop(Config())
    assert isinstance(loop, ControlLoop)
    counts = 10_000
    for k in range(5):
        loop.step(k * PERIOD_S, counts, counts)
        assert loop.elapsed_periods == 1
    loop.step(25 * PERIOD_S, counts, counts)
    assert loop.elapsed_periods == 21
    # the blocks are back on their one-period coefficients, bit for bit
    fresh = Observer(loop.observer.config, PERIOD_S)
    assert loop.observer._one == fresh._one
    assert (loop.observer._h, loop.observer._alpha) == (fresh._h, fresh._alpha)
    assert all(p.dt_s == p.period_s for p in loop._pids)
    loop.step(26 * PERIOD_S, counts, counts)
    assert loop.elapsed_periods == 1


# -- the drives and the plant ---------------------------------------------------------------


class Now:
    """A time source the test sets."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


@pytest.fixture
def masters() -> Iterator[tuple[RawMaster, RawMaster, Now]]:
    """Two identical raw masters; the first's drives run on a time source the test sets."""
    now = Now()
    made: list[tuple[RawMaster, can.BusABC]] = []
    for source in (now, None):
        channel = f"dmcd-sim-{uuid.uuid4()}"
        bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        made.append((RawMaster(channel, bus, time_source=source), bus))
    try:
        yield made[0][0], made[1][0], now
    finally:
        for m, bus in made:
            m.close()
            bus.shutdown()


def _enable_pushing(m: RawMaster, now: Now | None, permille: int) -> int:
    """Node 1 and 2 configured, consumer of the master's heartbeat (50 ms), enabled and
    pushing; returns the SYNCs sent (one per period)."""
    for node in (1, 2):
        m.configure(node)
        m.write(node, 0x1016, 1, (MASTER_ID << 16) | 50, 4)
    m.nmt(0x01)
    syncs = 0
    for cw in (0x06, 0x07, 0x0F, 0x0F, 0x0F):
        if now is not None:
            now.t_s = syncs * PERIOD_S
        m.send(0x700 + MASTER_ID, b"\x05")
        m.sync()
        syncs += 1
        m.send(0x201, RPDO1.pack(cw, permille))
        m.send(0x202, RPDO1.pack(cw, permille))
    return syncs


@pytest.mark.parametrize(("gap", "permille"), [(5, 600), (20, 600), (60, 600), (2000, 0)])
def test_a_sync_after_a_stall_finds_the_plant_where_one_period_syncs_would(
    masters: tuple[RawMaster, RawMaster, Now], gap: int, permille: int
) -> None:
    """One SYNC after ``gap`` periods of silence = ``gap`` SYNCs one period apart with no
    new RPDO: the plant stepped once per period under the last torques, bit for bit (at
    rest under zero torque the steps that change nothing are skipped: the same result)."""
    stalled, stepped, now = masters
    k = _enable_pushing(stalled, now, permille)
    assert _enable_pushing(stepped, None, permille) == k
    now.t_s = k * PERIOD_S
    stalled.sync()
    stepped.sync()  # the last RPDOs act from here on
    k += 1
    assert stalled.sim.drives[0].torque_nm == pytest.approx(permille / 4000)
    now.t_s = (k - 1 + gap) * PERIOD_S
    stalled.sync()
    for _ in range(gap):
        stepped.sync()
    assert (stalled.sim.cart.x_m != X0_M) == (permille != 0)  # it moved
    assert _state(stalled.sim.cart) == _state(stepped.sim.cart)
    assert stalled.sim.cart.time_s == stepped.sim.cart.time_s
    assert stalled.sim.clock.time_ns == stepped.sim.clock.time_ns
    assert stalled.sim.skipped_periods == gap - 1


def test_a_stall_beyond_the_heartbeat_timeout_quick_stops_the_drives_within_it(
    masters: tuple[RawMaster, RawMaster, Now],
) -> None:
    """The drives' consumer clock advances with the elapsed time: a 200 ms stall against
    a 50 ms timeout ends in EMCY 0x8130 and the torque off 50 ms into the stall, exactly
    as 200 one-period SYNCs without a heartbeat would."""
    stalled, stepped, now = masters
    k = _enable_pushing(stalled, now, 600)
    _enable_pushing(stepped, None, 600)
    now.t_s = k * PERIOD_S
    stalled.sync()
    stepped.sync()  # the last RPDOs act from here on
    k += 1
    now.t_s = (k - 1 + 200) * PERIOD_S
    frames = stalled.sync()
    assert _emcy_codes(frames, 1) == [0x8130] and _emcy_codes(frames, 2) == [0x8130]
    assert [d.torque_nm for d in stalled.sim.drives] == [0.0, 0.0]
    for _ in range(200):
        stepped.sync()
    assert _state(stalled.sim.cart) == _state(stepped.sim.cart)
    assert stalled.sim.cart.time_s == stepped.sim.cart.time_s


def test_the_wall_clock_source_advances_by_whole_periods_and_never_runs_ahead() -> None:
    assert WALL_CLOCK() > 0.0
    channel = f"dmcd-sim-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    now = Now()
    now.t_s = 100.0  # any origin: only differences count
    m = RawMaster(channel, bus, time_source=now)
    try:
        m.nmt(0x80)  # pre-operational: SYNCs are seen
        m.sync()
        assert m.sim.clock.ticks == 0
        now.t_s += 0.6e-3  # SYNCs a little late or early round to whole periods
        m.sync()
        now.t_s += 1.3e-3
        m.sync()
        assert m.sim.clock.ticks == 2
        now.t_s += 40e-3  # the process stalled; three SYNCs were waiting
        for _ in range(3):
            m.sync()
        assert m.sim.clock.ticks == 42  # the burst advances nothing after its first
        now.t_s += 3e-3  # no SYNC: idle_tick catches up to now
        m.sim.idle_tick()
        m.sim.idle_tick()
        assert m.sim.clock.ticks == 45
    finally:
        m.close()
        bus.shutdown()


@pytest.mark.parametrize("delay", [0, 1])
def test_the_direct_backend_advances_the_plant_by_the_periods_that_passed(delay: int) -> None:
    """Over a gap the torque is what a synchronous RPDO leaves acting: the last applied
    one (delay 1: the last written waits for the next SYNC), or the last written (0)."""
    stalled = DirectDrives(CartParams(), X0_M, PERIOD_S, delay)
    stepped = DirectDrives(CartParams(), X0_M, PERIOD_S, delay)
    for d in (stalled, stepped):
        for k, tau in enumerate((0.1, 0.2, 0.3)):
            d.sync(k * PERIOD_S)
            d.command(tau, tau)
    stalled.sync(2 * PERIOD_S + 30 * PERIOD_S)
    if delay:  # the RPDO of the last cycle waits for a SYNC: 0.2 acts over the whole gap
        stepped.command(0.2, 0.2)
    for k in range(3, 33):
        stepped.sync(k * PERIOD_S)
    assert _state(stalled.cart) == _state(stepped.cart)
    assert stalled.cart.x_m != X0_M


# -- the daemon over the CAN virtual bus ----------------------------------------------------


class Stalling(Harness):
    """The lockstep daemon of test_faults on a clock that skips deadlines on cue."""

    clock: SkippingClock

    def __init__(self, tmp_path: Path, overrides: list[str]) -> None:
        super().__init__(tmp_path, overrides)
        self.clock = SkippingClock(self.daemon.period)
        self.daemon.clock = self.clock
        self.clock.start()


@pytest.mark.parametrize(
    ("profile", "phase", "skipped"),
    [(p, phase, n) for p, phase in (("default", "move"), ("default", "standstill"),
                                    ("fast", "move")) for n in (5, 20, 60)],
)  # fmt: skip
def test_a_stall_the_supervisor_allows_ends_in_no_fault_and_the_cart_settles(
    tmp_path: Path, profile: str, phase: str, skipped: int
) -> None:
    """5, 20 or 60 deadlines skipped at half the move or 0.5 s after it: no fault, the
    velocity estimate right at the stall, the following error small, the cart settled
    within 3 µm (true position) as without the stall."""
    h = Stalling(tmp_path, FAST if profile == "fast" else [])
    try:
        h.cycles(300)
        assert h.status()["state"] == "holding"
        target = 0.05 + (0.2 if profile == "fast" else 0.05)
        h.call("move", position=target)
        h.cycles(1)
        loop, cart = h.daemon.axis.loop, h.daemon.backend.cart
        assert cart is not None
        duration = loop.ref_end_s - loop.ref_t0_s
        t_stall = loop.ref_t0_s + (0.5 * duration if phase == "move" else duration + 0.5)
        while (h.clock.k + 1) * PERIOD_S < t_stall:
            h.cycles(1)
        h.clock.skip_next(skipped)
        h.cycles(1)
        assert loop.elapsed_periods == skipped + 1
        v_err = loop.v_hat - cart.v_m_s
        fe = loop.x_ref - loop.x_meas
        peak = abs(fe)
        for _ in range(300):
            h.cycles(1)
            peak = max(peak, abs(loop.x_ref - loop.x_meas))
        while h.clock.k * PERIOD_S < loop.ref_end_s + 1.0:
            h.cycles(1)
        status = h.status()
        print(f"\nSTALL {profile} {phase} {skipped}: v̂ error {v_err * 1e3:.3f} mm/s, following "
              f"error {fe * 1e6:.1f} µm, peak {peak * 1e6:.1f} µm, settled "
              f"{abs(cart.x_m - target) * 1e6:.2f} µm")  # fmt: skip
        assert status["fault"] is None and status["state"] == "holding", status
        assert abs(v_err) < 5e-3  # one period's reading of the gap: 0.09 to 8.6 m/s off
        assert peak < 0.25e-3  # the limit is 0.5 mm at standstill, more when moving
        assert abs(cart.x_m - target) <= 3e-6
        assert status["cycle"]["skipped"] == skipped
    finally:
        h.close()


# -- the overrun fault at its default threshold ---------------------------------------------


def test_the_overrun_fault_comes_at_exactly_the_default_threshold(tmp_path: Path) -> None:
    """Defaults (the simulation's): 400 deadlines skipped within 1000 cycles. 399 pass;
    one more past the window's edge passes; 399 + 1 within it is the quick stop."""
    sup = Config().supervisor
    threshold, window = sup.overrun_skipped, sup.overrun_window_cycles
    assert (threshold, window) == (400, 1000)
    h = Stalling(tmp_path, [])
    try:
        h.cycles(300)
        assert h.status()["state"] == "holding"
        h.clock.skip_next(threshold - 1)
        h.cycles(1)
        k0 = h.clock.k
        assert h.status()["fault"] is None
        while h.clock.k < k0 + window - 2:
            h.cycles(1)
        h.clock.skip_next(1)  # at k0 + window: the first stall has left the window
        h.cycles(1)
        assert h.clock.k == k0 + window
        assert h.status()["fault"] is None
        h.cycles(10)
        h.clock.skip_next(threshold - 2)  # with the 1 before: one short
        h.cycles(1)
        assert h.status()["fault"] is None and h.status()["state"] == "holding"
        h.cycles(1)
        h.clock.skip_next(1)
        h.cycles(1)
        detail = faulted(h, "overruns")
        assert detail["values"]["skipped"] == threshold, detail
        print(f"\nOVERRUNS: {detail['cause']}")
        recover(h)
    finally:
        h.close()


def test_the_real_cart_keeps_the_strict_overrun_limit() -> None:
    from dmcd.config import load_yaml

    for name in ("cart.yaml", "cart-can.yaml"):  # the EtherCAT cart and the CAN one
        cart = load_yaml(Config, Path(__file__).resolve().parent.parent / "config" / name)
        skipped = cart.supervisor.overrun_skipped, cart.supervisor.overrun_window_cycles
        assert skipped == (100, 1000), name
        assert math.isfinite(cart.period_s)


# -- drives on a clock of their own: where in the cycle the master stalls ------------------


class Host:
    """The host of ``dmcd run`` with its drives in another process (``dmcd sim-drives``),
    in simulated time: one clock that the master's CLOCK_MONOTONIC, its sleeps and the
    drives' clock all read. Each wake-up is ``WAKE_NS`` late; a stall of the master
    (SIGSTOP ... SIGCONT) is put on cue at one of three places in its cycle."""

    WAKE_NS = 50_000

    def __init__(self) -> None:
        self.ns = 1_000 * 1_000_000_000  # any origin: only differences count
        self.stall_at: str | None = None  # where the next stall lands
        self.stall_ns = 0

    def now_ns(self) -> int:
        return self.ns

    def wall_s(self) -> float:
        """The drives' clock (the kernel's receive stamp of each SYNC in ``sim-drives``)."""
        return self.ns / 1e9

    def stall(self, where: str) -> None:
        if self.stall_at == where:
            self.stall_at = None
            self.ns += self.stall_ns

    def sleep_until(self, deadline_ns: int) -> None:
        self.ns = max(self.ns, deadline_ns) + self.WAKE_NS
        self.stall("in the sleep")


class OwnClockDrives(Harness):
    """The lockstep daemon of test_faults on a real-time clock read from ``Host``, its
    drives advancing by the host's time, as drives in a process of their own do."""

    def __init__(self, tmp_path: Path) -> None:
        self.state_dir = tmp_path / "state"
        config = apply_overrides(
            Config(), ["daemon.fifo_priority=0", f"daemon.state_dir={self.state_dir}"]
        )
        self.daemon = Daemon(config, str(tmp_path / "dmcd.sock"))
        self.daemon.backend = open_backend(config, 0.05)
        self.host = host = Host()
        self.clock = RealTimeClock(config.period_s, host.sleep_until, host.now_ns)  # type: ignore[assignment]
        self.daemon.build(self.clock)
        self.clock.start()
        assert self.daemon.backend.sim is not None
        self.sim = self.daemon.backend.sim
        self.sim.use_time_source(host.wall_s)
        self.next_id = 0
        drives = self.daemon.backend.bus  # the CanopenDrives: its lockstep hooks
        between, pump = drives.between, drives.pump
        assert between is not None and pump is not None

        def before_sync() -> None:  # woken, the last cycle's frames read: the SYNC is next
            between()
            host.stall("before the SYNC")

        def after_sync() -> None:  # the drives answered the SYNC: the torques are next
            pump()
            host.stall("after the SYNC")

        drives.between, drives.pump = before_sync, after_sync


@pytest.mark.parametrize("where", ["in the sleep", "before the SYNC", "after the SYNC"])
def test_a_master_stopped_anywhere_in_its_cycle_keeps_the_drives_own_clock_right(
    tmp_path: Path, where: str
) -> None:
    """Five stalls of 40 ms mid-move, as ``test_cross_process`` makes with SIGSTOP, each
    landing ``where`` in the master's cycle; the drives' time is the host's. Stopped
    between its wake-up and the SYNC, the master sends that SYNC 40 ms late: the drives
    latch the counts of 40 ms later than the cycle's t = k·T. Taken as the measurement
    at t (before the fix), a 1 mm error and a gap the observer saw as standing still
    ran the cart away: a following-error fault, as 3 of 30 cross-process runs on a
    loaded host. Now that SYNC's counts are not used (``late_sync``), the next cycle's
    measure the gap: no fault, the cart settles within 3 µm."""
    h = OwnClockDrives(tmp_path)
    try:
        h.cycles(300)
        assert h.status()["state"] == "holding"
        h.call("move", position=0.0)
        h.cycles(1)
        loop, cart = h.daemon.axis.loop, h.sim.cart
        t_move = loop.ref_t0_s
        peak = 0.0
        for stall in range(5):  # 0.8 s into the move, then every 0.6 s (the last at 3.2 s)
            while h.daemon.t_s + PERIOD_S < t_move + 0.8 + 0.6 * stall:
                h.cycles(1)
                peak = max(peak, abs(loop.x_ref - loop.x_meas))
            h.host.stall_at, h.host.stall_ns = where, 40_000_000
            h.cycles(1)
            assert h.host.stall_at is None  # it stalled there
            assert cart.v_m_s < -1e-3  # mid-move
        assert h.status()["state"] == "moving"
        while h.daemon.t_s < loop.ref_end_s + 1.0:
            h.cycles(1)
            peak = max(peak, abs(loop.x_ref - loop.x_meas))
        status = h.status()
        late = status["bus_anomalies"].get("late_sync", 0)
        print(f"\nSTALLED {where}: peak following error {peak * 1e6:.1f} µm, settled "
              f"{abs(cart.x_m) * 1e6:.2f} µm, late SYNCs {late}, skipped "
              f"{status['cycle']['skipped']}")  # fmt: skip
        assert status["fault"] is None and status["settled"], status
        assert status["cycle"]["skipped"] >= 5 * 39
        assert late == (5 if where == "before the SYNC" else 0)
        assert peak < 0.25e-3  # lockstep stalls of 60 periods: 75 µm
        assert abs(cart.x_m) <= 3e-6
    finally:
        h.close()


# -- settled after a stall near the end of a move --------------------------------------------


@pytest.mark.parametrize(
    ("target", "skipped", "before_end_ms"), [(0.1, 7, 259), (0.1, 20, 282), (0.02, 20, 351)]
)
def test_settled_after_a_stall_near_the_end_of_a_move_is_the_cart_within_3_um(
    tmp_path: Path, target: float, skipped: int, before_end_ms: int
) -> None:
    """A stall a quarter of a second before a move ends can leave the cart stuck by static
    friction a few µm off, held by a force of about 5 N: the motors then lead it by the
    gear deflection F/2k, 2.5 µm. Judged on the motors' position (before the fix), these
    three were "settled" with the cart 4.4, 4.0 and 4.5 µm off (test_daemon's 4.14 µm on
    a loaded host). Judged on the cart's (the encoders less the deflection, within the
    tolerance less half a count), ``wait settled`` answers with the cart within 3 µm."""
    h = Stalling(tmp_path, [])
    try:
        h.cycles(300)
        h.call("move", position=target)
        h.cycles(1)
        d, loop, cart = h.daemon, h.daemon.axis.loop, h.sim.cart
        window = d.config.daemon.settle_window_s
        while (h.clock.k + 1) * PERIOD_S < loop.ref_end_s - before_end_ms / 1000:
            h.cycles(1)
        h.clock.skip_next(skipped)
        h.cycles(1)
        deflection = 0.0
        for _ in range(5000):  # what ``wait until=settled`` answers on (``_check_waiters``)
            h.cycles(1)
            if not d.axis.moving:
                deflection = max(deflection, abs(loop.x_meas - cart.x_m))
            if d.axis.settled_since is not None and d.t_s - d.axis.settled_since >= window:
                break
        status = h.status()
        print(f"\nSETTLED {target} m after {skipped} skipped {before_end_ms} ms before the "
              f"end: {status['t'] - loop.ref_end_s:.3f} s after it, the cart "
              f"{(cart.x_m - target) * 1e6:+.2f} µm, reported "
              f"{(status['position'] - target) * 1e6:+.2f} µm, the motors up to "
              f"{deflection * 1e6:.2f} µm off the cart")  # fmt: skip
        assert status["settled"] and status["fault"] is None and not d.axis.moving, status
        assert abs(cart.x_m - target) <= 3e-6
        assert abs(status["position"] - target) <= 3e-6
        assert deflection > 2e-6  # what fooled the motors' reading
    finally:
        h.close()
