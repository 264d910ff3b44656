"""The master's SDO set-up of one EPOS3 (``dmcd.drives.epos3.configure``) against the
simulated drives: the drive-side protection is written, read back and compared.

canopen's SDO client blocks, so the simulated drives answer from their background pump;
a third bus on the channel records every frame. Every wait is bounded by the SDO timeout.
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, replace

import can
import canopen
import pytest

from dmcd.drives.eds import load_od
from dmcd.drives.epos3 import DriveSetupError, Epos3Setup, configure
from dmcd.plant import CartParams
from dmcd.sim import SimulatedCart

T = 1e-3
MASTER = 127


def setup_of(node_id: int, **changes: object) -> Epos3Setup:
    setup = Epos3Setup(
        node_id=node_id, mode="cst", master_node_id=MASTER, heartbeat_timeout_ms=100,
        drive_heartbeat_ms=50, abort_connection="quick_stop", rated_torque_mnm=250,
        max_torque_permille=2000, current_limit_ma=15000, sdo_timeout_s=0.5,
    )  # fmt: skip
    return replace(setup, **changes)  # type: ignore[arg-type]


@dataclass
class Rig:
    network: canopen.Network
    sim: SimulatedCart
    spy: can.BusABC

    def configure(self, setup: Epos3Setup) -> canopen.RemoteNode:
        self.sim.start_thread()
        try:
            return configure(self.network, load_od(setup.node_id), setup)
        finally:
            self.sim.stop_thread()

    def frames(self) -> list[can.Message]:
        out = []
        while (msg := self.spy.recv(0.0)) is not None:
            out.append(msg)
        return out


@pytest.fixture
def rig() -> Iterator[Rig]:
    channel = f"dmcd-setup-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
             for _ in range(3)]  # fmt: skip
    master_bus, sim_bus, spy = buses
    sim = SimulatedCart(sim_bus, CartParams(), 0.05, T)
    network = canopen.Network(master_bus)
    notifier = can.Notifier(master_bus, network.listeners, 0.05)
    try:
        yield Rig(network, sim, spy)
    finally:
        notifier.stop()
        sim.close()
        for bus in buses:
            bus.shutdown()


def _sdo_requests(frames: list[can.Message], node: int) -> list[tuple[str, int, int]]:
    """("write" | "read", index, sub) of every SDO request the master sent to ``node``."""
    out = []
    for f in frames:
        if f.arbitration_id == 0x600 + node and len(f.data) == 8:
            kind = {0x20: "write", 0x40: "read"}.get(f.data[0] & 0xE0)
            if kind is not None:
                index, sub = struct.unpack_from("<HB", f.data, 1)
                out.append((kind, index, sub))
    return out


PROTECTION = ((0x1016, 1), (0x1017, 0), (0x6007, 0))


@pytest.mark.parametrize("mode", ["cst", "current"])
def test_protection_is_written_then_read_back_and_the_drive_holds_it(rig: Rig, mode: str) -> None:
    for node in (1, 2):
        rig.configure(setup_of(node, mode=mode))
    requests = _sdo_requests(rig.frames(), 1)
    for index, sub in PROTECTION:
        written = requests.index(("write", index, sub))
        assert ("read", index, sub) in requests[written:], f"0x{index:04X}:{sub} not read back"
    # every object written is read back after the last write
    last_write = max(i for i, r in enumerate(requests) if r[0] == "write")
    reads = {(i, s) for kind, i, s in requests[last_write:] if kind == "read"}
    assert {(i, s) for kind, i, s in requests if kind == "write"} <= reads
    assert (0x6061, 0) in reads  # the mode display too
    if mode == "current":
        assert (0x6410, 2) in reads
    for drive in rig.sim.drives:
        assert [(w.producer, w.timeout_ns) for w in drive.watches] == [(MASTER, 100_000_000)]
        assert drive.hb_period_ns == 50_000_000
        assert drive.abort_option == 3
        assert drive.nmt_state == 0x05  # operational: the set-up went through


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        ((0x1016, 1), "0x1016:1 Consumer heartbeat time 1: wrote 0x007F0064 (node 127, "
                      "100 ms), read 0x00000000 (node 0, 0 ms)"),
        ((0x1017, 0), "0x1017:0 Producer heartbeat time: wrote 50, read 0"),
        ((0x6007, 0), "0x6007:0 Abort connection option code: wrote 3, read 1"),
    ],
    ids=["heartbeat-consumer", "producer-heartbeat", "abort-connection"],
)  # fmt: skip
def test_a_protection_write_the_drive_ignores_fails_the_set_up(
    rig: Rig, obj: tuple[int, int], message: str
) -> None:
    drive = rig.sim.drives[1]
    drive.faults.ignore_sdo_writes = frozenset({obj})
    rig.configure(setup_of(1))  # the other drive is fine
    with pytest.raises(DriveSetupError) as failed:
        rig.configure(setup_of(2))
    assert str(failed.value) == f"node 2: read-back: {message}"
    assert drive.ignored_sdo_writes == 1
    assert drive.nmt_state == 0x7F  # never set operational


def test_every_mismatch_is_listed(rig: Rig) -> None:
    drive = rig.sim.drives[0]
    drive.faults.ignore_sdo_writes = frozenset({(0x1017, 0), (0x6072, 0)})
    with pytest.raises(DriveSetupError) as failed:
        rig.configure(setup_of(1))
    assert str(failed.value) == (
        "node 1: read-back: 2 objects differ: 0x1017:0 Producer heartbeat time: wrote 50, "
        "read 0; 0x6072:0 Max torque: wrote 2000, read 1000"
    )


def test_after_reset_communication_the_set_up_must_be_written_again(rig: Rig) -> None:
    """The sim's drive has nothing stored (no 0x1010): NMT reset communication puts the
    communication area (0x1000-0x1FFF) back to the EDS defaults; 0x6000+ stays."""
    node = rig.configure(setup_of(1))
    node.nmt.send_command(0x82)
    rig.sim.start_thread()
    try:
        assert node.sdo.upload(0x1016, 1) == b"\0\0\0\0"  # heartbeat consumer off
        assert node.sdo.upload(0x1017, 0) == b"\0\0"  # no heartbeat
        assert node.sdo.upload(0x1A00, 0) == b"\x01"  # TPDO1: the default mapping
        assert node.sdo.upload(0x1800, 2) == b"\xff"  # event-driven: nothing on SYNC
        assert node.sdo.upload(0x6007, 0) == b"\x03\x00"  # application area: kept
        assert node.sdo.upload(0x6060, 0) == b"\x0a"
    finally:
        rig.sim.stop_thread()
    drive = rig.sim.drives[0]
    assert len(drive.watches) == 0 and drive.hb_period_ns == 0 and drive.nmt_state == 0x7F
    rig.configure(setup_of(1))  # set up again: everything back and read back
    watches = rig.sim.drives[0].watches  # looked up again: mypy narrowed the old one to ()
    assert [w.producer for w in watches] == [MASTER] and drive.hb_period_ns == 50_000_000


# -- the cycle's period and the polarity ---------------------------------------------------


@pytest.mark.parametrize(
    ("period_us", "expected"),
    [(1000, (1, -3)), (2000, (2, -3)), (500, (5, -4)), (2500, (25, -4)), (250, (25, -5)),
     (100_000, (100, -3)), (10, (1, -5)), (7, (7, -6))],
)  # fmt: skip
def test_interpolation_period_is_value_times_ten_to_the_index(
    period_us: int, expected: tuple[int, int]
) -> None:
    from dmcd.drives.epos3 import interpolation_period

    value, index = interpolation_period(period_us)
    assert (value, index) == expected
    assert value * 10.0**index == pytest.approx(period_us * 1e-6, rel=1e-12)


def test_a_period_0x60c2_cannot_carry_is_refused() -> None:
    from dmcd.drives.epos3 import interpolation_period

    with pytest.raises(ValueError, match="333 µs"):
        interpolation_period(333)


def test_period_and_polarity_are_written_read_back_and_held(rig: Rig) -> None:
    from dmcd.drives.epos3 import POLARITY_REVERSED

    rig.configure(setup_of(1, period_us=2000))
    rig.configure(setup_of(2, period_us=2000, polarity=POLARITY_REVERSED))
    requests = _sdo_requests(rig.frames(), 2)
    for obj in ((0x1006, 0), (0x60C2, 1), (0x60C2, 2), (0x607E, 0)):
        written = requests.index(("write", *obj))
        assert ("read", *obj) in requests[written:], f"0x{obj[0]:04X}:{obj[1]} not read back"
    a, b = rig.sim.drives
    assert (a.cycle_period_us, b.cycle_period_us) == (2000, 2000)
    assert a.interpolation_period_s == b.interpolation_period_s == pytest.approx(0.002)
    assert (a.glue.value(0x607E), b.glue.value(0x607E)) == (0, 0xC0)


def test_a_polarity_the_drive_ignores_fails_the_set_up_naming_it(rig: Rig) -> None:
    from dmcd.drives.epos3 import POLARITY_REVERSED

    rig.sim.drives[0].faults.ignore_sdo_writes = frozenset({(0x607E, 0)})
    with pytest.raises(DriveSetupError) as failed:
        rig.configure(setup_of(1, polarity=POLARITY_REVERSED))
    assert str(failed.value) == "node 1: read-back: 0x607E:0 Polarity: wrote 192, read 0"


def test_the_drive_refuses_a_half_polarity(rig: Rig) -> None:
    """Position reversed but not velocity (0x80) or the reverse (0x40): refused with an
    SDO abort (value range), which the set-up reports naming node, step and object."""
    with pytest.raises(DriveSetupError, match=r"node 1: polarity: writing 0x607E:0 = 128"):
        rig.configure(setup_of(1, polarity=0x80))


def test_reset_communication_keeps_0x60c2_and_polarity_and_drops_0x1006(rig: Rig) -> None:
    """0x1006 is in the communication area (back to 0 on reset communication), 0x60C2 and
    0x607E in the application area (kept; reset node puts them back)."""
    from dmcd.drives.epos3 import POLARITY_REVERSED

    node = rig.configure(setup_of(1, period_us=2000, polarity=POLARITY_REVERSED))
    node.nmt.send_command(0x82)
    rig.sim.start_thread()
    try:
        assert node.sdo.upload(0x1006, 0) == b"\0\0\0\0"
        assert node.sdo.upload(0x60C2, 1) == b"\x02"
        assert node.sdo.upload(0x607E, 0) == b"\xc0"
    finally:
        rig.sim.stop_thread()
    rig.sim.drives[0].reboot()  # reset node: every object to its power-on value
    drive = rig.sim.drives[0]
    assert drive.glue.value(0x607E) == 0 and drive.glue.value(0x60C2, 2) == -3


def test_a_drive_without_0x607e_runs_normal_polarity_only(rig: Rig) -> None:
    """A CiA 402 drive without the polarity object (an EPOS2 has none): normal polarity
    sets up (nothing to write), reversed fails naming the object."""
    from dmcd.drives.epos3 import POLARITY_REVERSED

    for drive in rig.sim.drives:
        del drive.node.object_dictionary[0x607E]
    rig.configure(setup_of(1))
    assert rig.sim.drives[0].nmt_state == 0x05
    with pytest.raises(DriveSetupError, match=r"node 2: polarity: writing 0x607E:0 = 192"):
        rig.configure(setup_of(2, polarity=POLARITY_REVERSED))
