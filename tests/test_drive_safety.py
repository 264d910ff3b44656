"""The real cart's defaults: the dead-master distance (``dmcd.drives.safety``) the README
quotes, checked against the simulated cart; the bus budget of the faster heartbeat; the
limits' validation; the paced enable and the start-up hold cycles (``dmcd.drives.startup``).

Nothing here opens a real interface; the start-up tests run the real-bus code on a
python-can virtual bus with the simulated drives and an injected clock.
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from dmcd.config import apply_overrides, load_yaml
from dmcd.drives import cia402
from dmcd.drives.canopen_backend import CanopenDrives
from dmcd.drives.safety import bus_time, dead_master, frame_bits, full_torque_acceleration_m_s2
from dmcd.drives.startup import Pacer
from dmcd.errors import ConfigError
from dmcd.runtime.backends import (
    configure_over_sdo,
    enable,
    heartbeat_timeout_s,
    hold,
    open_backend,
)
from dmcd.schema import Config
from dmcd.sim import SimDriveConfig, SimulatedCart

CART = Path(__file__).resolve().parents[1] / "config" / "cart-can.yaml"  # the CAN cart
ETHERCAT_CART = CART.parent / "cart.yaml"  # the seed's cart: EPOS3 70/10 on EtherCAT
T = 1e-3
MASTER_BEAT = 0x700 + 127


def cart() -> Config:
    return load_yaml(Config, CART)


# -- the figures ---------------------------------------------------------------------------


def test_full_torque_acceleration_is_the_spec_cart_s() -> None:
    """docs/model.md §6: 2 × 0.5 N·m × 5 / 0.01 m = 500 N on 8 kg + 2 × 1e-5 × 500² = 13 kg."""
    assert full_torque_acceleration_m_s2(Config()) == pytest.approx(500.0 / 13.0, rel=1e-12)
    # the README's 36.5 m/s² is with the split's preload (eps_bw 0.05 N·m) pulling against
    preload = Config().split.eps_bw * 5.0 / 0.01
    assert (500.0 - preload) / 13.0 == pytest.approx(36.5, abs=0.05)


def test_cart_can_yaml_dead_master_distance_is_within_a_few_millimetres() -> None:
    """The README's figures: heartbeat every 2 ms, consumer 10 ms: 1.92 mm from rest,
    2.32 mm from move.vmax; the old 500 ms was 4.8 m."""
    config = cart()
    assert (config.drives.master_heartbeat_ms, config.drives.heartbeat_timeout_ms) == (2, 10)
    rest = dead_master(config)
    assert round(rest.distance_m * 1e3, 2) == 1.92
    assert round(rest.speed_at_reaction_m_s, 3) == 0.385
    assert round(dead_master(config, config.move.vmax).distance_m * 1e3, 2) == 2.32
    assert rest.tolerated_stall_s == pytest.approx(0.008)
    old = dead_master(apply_overrides(config, ["drives.heartbeat_timeout_ms=500"]))
    assert round(old.distance_m, 1) == 4.8
    # the embedded simulation is lenient on purpose (a VM's stalls): not the real cart's
    assert dead_master(Config()).tolerated_stall_s == pytest.approx(0.9)


def test_bus_budget_of_the_faster_heartbeat() -> None:
    """429 µs today (the README's measured figure, from a --canlog); every 2 ms a 1-byte
    heartbeat of 55 bits adds 27.5 µs: 456 µs of the 1000 µs cycle."""
    assert frame_bits(0) == (47, 47 + 8) and frame_bits(1) == (55, 65)
    assert frame_bits(8) == (111, 135)  # docs/canopen.md's 8-byte frame
    today = bus_time(Config())
    assert round(today.per_cycle_us) == 429 and round(today.worst_case_us) == 517
    ours = bus_time(cart())
    assert round(ours.per_cycle_us) == 456 and round(ours.worst_case_us) == 549
    assert ours.load < 0.5


def test_the_safety_module_prints_the_figures(capsys: pytest.CaptureFixture[str]) -> None:
    from dmcd.drives.safety import main

    assert main([str(CART)]) == 0
    out = capsys.readouterr().out
    assert "dead master, from rest: 1.92 mm, 0.385 m/s" in out
    assert "master heartbeat every 2 ms, drives' consumer time 10 ms" in out
    assert "455.6 µs per 1000 µs cycle" in out


def test_the_ethercat_cart_waits_for_its_sm_watchdog_instead(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """cart.yaml on EtherCAT: the slaves' SM watchdog (heartbeat_timeout_ms, 10 ms) is
    the wait: the same distance as the CAN cart's consumer time; a stall is noticed
    beyond the watchdog less one period (a process-data frame every period, no
    heartbeat); no CAN bus time."""
    from dmcd.drives.safety import main

    config = load_yaml(Config, ETHERCAT_CART)
    assert config.drives.bus == "ethercat" and config.drives.heartbeat_timeout_ms == 10
    rest = dead_master(config)
    assert round(rest.distance_m * 1e3, 2) == 1.92
    assert rest.tolerated_stall_s == pytest.approx(0.009)
    assert main([str(ETHERCAT_CART)]) == 0
    out = capsys.readouterr().out
    assert (
        "EtherCAT: the slaves' SM watchdog 10 ms (drives.heartbeat_timeout_ms), a "
        "process-data frame every 1 ms: a master stall up to 9 ms goes unnoticed" in out
    )
    assert "dead master, from rest: 1.92 mm, 0.385 m/s" in out
    assert "bus: EtherCAT, one process-data frame per cycle (no CAN bus time)" in out
    assert "heartbeat" not in out.replace("heartbeat_timeout_ms", "")


def test_the_simulated_cart_covers_no_more_than_the_figure_while_the_drives_wait() -> None:
    """Lockstep, cart.yaml's heartbeat figures on the simulated drives: full torque on
    both motors from rest, then the master dies right after a heartbeat: no heartbeat
    and no RPDO any more, the drives holding the last torque (the SYNCs go on only as
    the simulation's clock). The distance until the drives' consumers react is at most
    the computed one (friction, the backlash and the RPDO's one-cycle delay only take
    from it) and most of it."""
    d = cart().drives
    beat, wait = d.master_heartbeat_ms, d.heartbeat_timeout_ms
    config = apply_overrides(Config(), [f"drives.master_heartbeat_ms={beat}",
                                        f"drives.heartbeat_timeout_ms={wait}"])  # fmt: skip
    backend = open_backend(config, 0.05)
    try:
        bus, sim = backend.bus, backend.sim
        assert isinstance(bus, CanopenDrives) and sim is not None
        period = config.period_s
        k = 0  # the simulated drives' time is the master's cycle time, k·T

        def cycle() -> None:
            nonlocal k
            bus.sync(k * period)
            k += 1

        while bus.cycle % bus.heartbeat_every != 0:  # the next cycle carries a heartbeat
            cycle()
            bus.command(0.0, 0.0)
        x0 = sim.cart.x_m
        cycle()  # its heartbeat: the last one
        bus.heartbeat_every = 10**9
        tau = d.torque_max_nm
        bus.command(tau, tau)
        waited = 0
        while True:
            cycle()  # the simulated drives' time: one period per SYNC
            waited += 1
            if any(drv.torque_nm == 0.0 for drv in sim.drives):
                break
            assert waited < 200, "the drives never reacted to the silent master"
        assert all(drv.state == cia402.State.QUICK_STOP_ACTIVE for drv in sim.drives)
        assert all(drv.torque_nm == 0.0 for drv in sim.drives)
        # the consumer trips once more than the consumer time has passed (1 ms SYNCs)
        assert waited == d.heartbeat_timeout_ms + 1
        travelled = sim.cart.x_m - x0
        figure = dead_master(config).distance_m
        print(f"\nsimulated dead master: {travelled * 1e3:.3f} mm (figure {figure * 1e3:.3f} mm)")
        assert 0.6 * figure <= travelled <= figure
    finally:
        backend.close()


# -- validation ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("drives.torque_max_nm=0.6", "drives.torque_max_nm (0.6 N·m) must not exceed "
                                     "current_limit_a × torque_constant_nm_per_a"),
        ("drives.current_limit_a=10", "drives.torque_max_nm (0.5 N·m) must not exceed"),
        ("drives.current_limit_a=70", "drives.current_limit_a must be in [0.001, 65.535] A"),
        ("drives.polarity=[normal,backwards]", "drives.polarity[1]"),
        ("drives.heartbeat_timeout_ms=2", "heartbeat_timeout_ms (2) must exceed "
                                          "master_heartbeat_ms"),
        ("period_s=0.000333", "period_s = 0.000333 s cannot be given to the drives"),
    ],
)  # fmt: skip
def test_limits_and_polarity_are_checked_naming_the_field(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as failed:
        apply_overrides(Config(), [override])
    assert message in str(failed.value)


@pytest.mark.parametrize("path", [ETHERCAT_CART, CART], ids=["cart.yaml", "cart-can.yaml"])
def test_cart_yaml_names_the_motor_data_to_fill_in(path: Path) -> None:
    text = path.read_text()
    assert "YOUR MOTORS' DATA" in text and "placeholders, not facts" in text
    for key in ("rated_torque_nm", "torque_constant_nm_per_a", "current_limit_a",
                "torque_max_nm", "polarity"):  # fmt: skip
        assert f"  {key}:" in text
    d = load_yaml(Config, path).drives
    assert d.torque_max_nm <= d.current_limit_a * d.torque_constant_nm_per_a


# -- start-up on a real bus: paced, and never without a heartbeat -------------------------


class FakeClock:
    """CLOCK_MONOTONIC for a Pacer: sleeping to a deadline jumps there (and records it)."""

    def __init__(self) -> None:
        self.now = 1_000_000_000
        self.deadlines: list[int] = []

    def now_ns(self) -> int:
        return self.now

    def sleep(self, deadline_ns: int) -> None:
        self.deadlines.append(deadline_ns)
        self.now = max(self.now, deadline_ns) + 50_000  # each cycle takes 50 µs


class Sent(can.Listener):
    """The frames the master sends, with the cycle time it stamps them with."""

    def __init__(self) -> None:
        self.frames: list[tuple[float, int]] = []

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_rx:
            self.frames.append((msg.timestamp, msg.arbitration_id))


@pytest.fixture
def drives() -> Iterator[tuple[CanopenDrives, SimulatedCart, Sent]]:
    """The real-bus path's master over a virtual bus, the simulated drives pumped in the
    caller's thread (the keeper's thread in turn): lockstep, so nothing waits on them."""
    config = apply_overrides(Config(), ["drives.master_heartbeat_ms=2",
                                        "drives.heartbeat_timeout_ms=10"])  # fmt: skip
    channel = f"dmcd-startup-{uuid.uuid4().hex}-virtual"
    master_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    sim_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    d = config.drives
    sim = SimulatedCart(sim_bus, config.plant, 0.05, T, d.node_ids,
                        SimDriveConfig(rated_torque_nm=d.rated_torque_nm))  # fmt: skip
    sent = Sent()
    configure_over_sdo(master_bus, sim, config, None, None)
    bus = CanopenDrives(master_bus, d.node_ids, d.units(), d.mode, T, d.master_node_id,
                        d.master_heartbeat_ms / 1000.0, pump=sim.pump, listener=sent,
                        drive_heartbeat_timeout_s=heartbeat_timeout_s(config),
                        between=sim.between_cycles)  # fmt: skip
    try:
        yield bus, sim, sent
    finally:
        bus.take_over()
        sim.close()
        master_bus.shutdown()
        sim_bus.shutdown()


def test_enable_is_paced_on_absolute_deadlines_and_the_hold_cycles_go_on(
    drives: tuple[CanopenDrives, SimulatedCart, Sent],
) -> None:
    bus, sim, sent = drives
    clock = FakeClock()
    t0 = clock.now
    pacer = Pacer(T, clock.now_ns, clock.sleep)
    enable(bus, 100, T, pacer)
    enable_cycles = bus.cycle
    assert bus.enabled and enable_cycles > 2
    keeper = hold(bus, pacer, max_s=0.05)
    keeper.thread.join(5.0)  # the fake clock: 50 cycles run through at once
    assert not keeper.thread.is_alive() and keeper.cycles == 50 and keeper.error is None
    # one deadline per cycle (the first at once), t0 + k·T, none skipped, none doubled
    total = enable_cycles + keeper.cycles
    assert clock.deadlines == [t0 + k * 1_000_000 for k in range(1, total)]
    # the master's heartbeat every 2 cycles from the enable's first on, no gap at the
    # hand-over from the enable to the hold cycles
    beats = [t for t, cob in sent.frames if cob == MASTER_BEAT]
    assert beats[0] == 0.0 and len(beats) == (total + 1) // 2  # cycles 0, 2, 4 ...
    assert all(b - a == pytest.approx(0.002) for a, b in itertools.pairwise(beats))
    syncs = [t for t, cob in sent.frames if cob == 0x080]
    assert syncs == pytest.approx([k * T for k in range(total)])
    assert bus.log_offset_s == pytest.approx(total * T)  # the run's t = 0 comes next
    assert all(d.state == cia402.State.OPERATION_ENABLED for d in sim.drives)
    assert bus.fault is None


def test_the_cycle_takes_over_from_the_hold_cycles(
    drives: tuple[CanopenDrives, SimulatedCart, Sent],
) -> None:
    bus, _sim, _sent = drives
    pacer = Pacer(T, time.monotonic_ns)
    enable(bus, 100, T, pacer)
    keeper = hold(bus, pacer, max_s=10.0)
    time.sleep(0.02)  # start-up work of the daemon's; how many hold cycles ran: any
    bus.sync(0.0)  # the cycle's first
    bus.command(0.0, 0.0)
    assert bus.keeper is None and keeper.stopped
    keeper.thread.join(1.0)
    assert not keeper.thread.is_alive()
    ran = keeper.cycles
    time.sleep(0.01)
    assert keeper.cycles == ran  # no more from the thread: the cycle owns the bus
    assert bus.fault is None and bus.enabled


def test_a_hung_start_up_ends_the_heartbeat_and_the_drives_react(
    drives: tuple[CanopenDrives, SimulatedCart, Sent],
) -> None:
    """The hold cycles stop by themselves after max_s: a start-up that never reaches its
    first cycle does not keep the drives alive; their consumers see the master go."""
    bus, sim, _sent = drives
    clock = FakeClock()
    pacer = Pacer(T, clock.now_ns, clock.sleep)
    enable(bus, 100, T, pacer)
    keeper = hold(bus, pacer, max_s=0.02)
    keeper.thread.join(5.0)
    assert not keeper.thread.is_alive() and keeper.cycles == 20
    # the bus stays alive (another node's traffic, here the simulated drives' own time):
    # SYNCs without a heartbeat, as a master whose cycle never starts
    bus.keeper = None
    bus.heartbeat_every = 10**9
    for _ in range(20):
        bus.sync(0.0)
        bus.command(0.0, 0.0)
    assert all(d.state != cia402.State.OPERATION_ENABLED for d in sim.drives)
    assert all(any(code == 0x8130 for _, code, _ in d.emcy) for d in bus.drives)


def test_a_failing_bus_under_the_hold_cycles_is_a_latched_bus_fault(
    drives: tuple[CanopenDrives, SimulatedCart, Sent],
) -> None:
    bus, _sim, _sent = drives
    clock = FakeClock()
    pacer = Pacer(T, clock.now_ns, clock.sleep)
    enable(bus, 100, T, pacer)
    failing = threading.Event()

    def recv(timeout: float | None = None) -> can.Message | None:
        failing.set()
        raise can.CanOperationError("link down")

    bus.bus.recv = recv  # type: ignore[method-assign]
    keeper = hold(bus, pacer, max_s=1.0)
    keeper.thread.join(5.0)
    assert failing.is_set() and isinstance(keeper.error, can.CanOperationError)
    bus.take_over()
    assert bus.fault is not None and "start-up hold cycles failed" in bus.fault
    assert bus.fault_kind == "bus" and bus.needs_setup
