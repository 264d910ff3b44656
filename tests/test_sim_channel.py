"""Simulated pairs behind one bus end (``SimulatedChannel``) against one end per pair.

The embedded machine puts every simulated pair of a channel behind one python-can bus end.
What the master sees (every frame, in order), what each pair counts and where its cart
goes must be exactly what one end per pair gives: both are run here side by side through
the same SDO set-up and the same lockstep script (enable, torques, a reboot, a bus-off, a
fault), and compared frame for frame, float for float. A pair listening to another pair's
frames (a drive watching another drive's heartbeat) takes them where its own end would
have queued them.
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import pytest

from dmcd.config import apply_overrides
from dmcd.drives.sdo_setup import configure_nodes
from dmcd.plant import CartParams
from dmcd.runtime.backends import setups
from dmcd.schema import Config
from dmcd.sim import SimDriveConfig, SimulatedCart
from dmcd.sim.channel import SimulatedChannel
from dmcd.sim.virtual import LeanVirtualBus, open_virtual

T = 0.001
RPDO1 = struct.Struct("<Hh")  # controlword, target torque (‰)
PAIRS = ((1, 2), (3, 4), (5, 6))
COUNTERS = ("frames_received", "foreign_frames", "unknown_frames", "ignored_frames",
            "malformed_frames", "handler_errors", "lost_frames", "ignored_syncs")  # fmt: skip


@dataclass
class Bench:
    """A master end and three simulated pairs on one fresh virtual channel."""

    master: LeanVirtualBus
    carts: list[SimulatedCart]
    pump: Callable[[], object]
    between: Callable[[], object]
    ends: list[LeanVirtualBus]
    seen: list[tuple[int, int, bytes]] = field(default_factory=list)  # (cycle, cob, data)
    heard: list[tuple[int, int, int, str]] = field(default_factory=list)  # relayed, see below

    def close(self) -> None:
        for cart in self.carts:
            cart.close()
        for bus in (*self.ends, self.master):
            bus.shutdown()


def config(nodes: tuple[int, int]) -> Config:
    return apply_overrides(Config(), [f"drives.node_ids=[{nodes[0]}, {nodes[1]}]"])


def build(shared: bool) -> Bench:
    name = f"t-{uuid.uuid4().hex}"
    master = open_virtual(name)
    cfg = SimDriveConfig()
    carts: list[SimulatedCart] = []
    ends: list[LeanVirtualBus] = []
    channel: SimulatedChannel | None = None
    if shared:
        end = open_virtual(name)
        ends.append(end)
        channel = SimulatedChannel(end)
    for i, nodes in enumerate(PAIRS):
        if channel is None:
            end = open_virtual(name)
            ends.append(end)
        cart = SimulatedCart(end, CartParams(), 0.01 * i, T, nodes, cfg, channel=channel)
        carts.append(cart)
    for cart, nodes in zip(carts, PAIRS, strict=True):
        configure_nodes(master, setups(config(nodes)), channel or cart, None, None)
    if channel is not None:
        return Bench(master, carts, channel.pump, channel.between_cycles, ends)

    def pump() -> None:
        for c in carts:
            c.pump()

    def between() -> None:
        for c in carts:
            c.between_cycles()

    return Bench(master, carts, pump, between, ends)


def cycle(b: Bench, k: int, controlword: int, permille: int) -> None:
    """One lockstep cycle as ``CanBus`` runs it: between, SYNC (+ heartbeat), pump, read,
    then the RPDOs."""
    b.between()
    while (msg := b.master.recv(0.0)) is not None:
        b.seen.append((k, msg.arbitration_id, bytes(msg.data)))
    b.master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    if k % 100 == 0:
        b.master.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
    b.pump()
    while (msg := b.master.recv(0.0)) is not None:
        b.seen.append((k, msg.arbitration_id, bytes(msg.data)))
    for i, (na, nb) in enumerate(PAIRS):
        for node, sign in ((na, 1), (nb, -1)):
            data = RPDO1.pack(controlword, sign * permille * (i + 1) if permille else 0)
            b.master.send(can.Message(arbitration_id=0x200 + node, data=data,
                                      is_extended_id=False))  # fmt: skip


def script(b: Bench) -> None:
    """Enable every drive, torques, a reboot of one drive, a bus-off and back, a fault."""
    words = [0x06] * 3 + [0x07] * 3 + [0x0F] * 400
    for k, cw in enumerate(words):
        cycle(b, k, cw, 40 if k > 20 else 0)
        if k == 150:
            b.carts[1].drives[0].reboot()
        if k == 200:
            b.carts[0].bus_off()
        if k == 230:
            b.carts[0].bus_on()
        if k == 260:
            b.carts[2].drives[1].raise_fault()
    cycle(b, len(words), 0x0F, 0)
    b.pump()  # the last frames counted everywhere


def state(b: Bench) -> list[object]:
    out: list[object] = []
    for cart in b.carts:
        out.append(repr(cart.cart.state()))
        out.append([getattr(cart, c) for c in COUNTERS])
        out.append([(d.state, d.nmt_state, d.malformed_frames, d.ignored_pdos) for d in
                    cart.drives])  # fmt: skip
        out.append((cart.clock.syncs, cart.clock.ticks, cart.network.frames_sent,
                    cart.network.frames_lost))  # fmt: skip
    return out


@pytest.fixture
def pair_of_benches() -> Iterator[tuple[Bench, Bench]]:
    own, shared = build(False), build(True)
    yield own, shared
    own.close()
    shared.close()


def test_one_end_for_all_pairs_is_one_end_per_pair_frame_for_frame(
    pair_of_benches: tuple[Bench, Bench],
) -> None:
    own, shared = pair_of_benches
    assert shared.seen == own.seen == []
    script(own)
    script(shared)
    assert len(own.seen) > 2000  # TPDOs, heartbeats, boot-ups, EMCYs
    assert shared.seen == own.seen
    assert state(shared) == state(own)
    assert all(c.foreign_frames > 1000 for c in shared.carts)  # the other pairs' PDOs
    assert shared.carts[0].lost_frames > 0 and shared.carts[2].drives[1].state.name == "FAULT"


class Recorder:
    """What the pairs of a bench handle on some COB-IDs: (cycle, COB-ID, pair, phase)."""

    def __init__(self, b: Bench) -> None:
        self.b = b
        self.k = 0
        self.phase = "set-up"
        self.pump = b.pump
        b.pump = self.pumped

    def listen(self, pair: int, cob: int) -> None:
        def heard(cob_id: int, data: bytes | bytearray, timestamp: float) -> None:
            self.b.heard.append((self.k, cob_id, pair, self.phase))

        self.b.carts[pair].network.subscribe(cob, heard)

    def pumped(self) -> None:
        self.phase = "pump"
        self.pump()
        self.phase = "between"


def test_a_pair_listening_to_another_pairs_frames_takes_them_where_its_own_end_would(
    pair_of_benches: tuple[Bench, Bench],
) -> None:
    # x's first drive watches y's heartbeat, y's and z's each the one of the pair before:
    # the frames come through the channel's end, in arrival order, to each at its turn
    for b in pair_of_benches:
        rec = Recorder(b)
        for pair, cob in enumerate((0x703, 0x701, 0x704)):
            rec.listen(pair, cob)
            rec.listen(pair, 0x200 + PAIRS[pair][0])  # its own RPDO: against the master's
        for k in range(300):
            rec.k = k
            cycle(b, k, 0x0F if k > 5 else 0x06, 0)
            if k == 120:
                b.carts[1].drives[0].reboot()  # a boot-up outside any pump
        b.pump()
    own, shared = pair_of_benches
    assert {cob for _, cob, _, _ in own.heard} == {0x701, 0x703, 0x704, 0x201, 0x203, 0x205}
    assert shared.heard == own.heard
    assert shared.seen == own.seen
    assert state(shared) == state(own)


def test_a_channel_needs_a_lean_virtual_end_and_its_pairs_on_it() -> None:
    name = f"t-{uuid.uuid4().hex}"
    plain = can.Bus(interface="virtual", channel=name)
    end, other = open_virtual(name), open_virtual(name)
    try:
        with pytest.raises(TypeError, match="LeanVirtualBus"):
            SimulatedChannel(plain)  # type: ignore[arg-type]
        channel = SimulatedChannel(end)
        with pytest.raises(ValueError, match="channel's bus end"):
            SimulatedCart(other, CartParams(), 0.0, T, channel=channel)
    finally:
        for bus in (plain, end, other):
            bus.shutdown()
