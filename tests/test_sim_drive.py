"""The simulated EPOS3 drives (dmcd.sim) against masters that know nothing of dmcd.

Two masters: plain ``canopen`` (RemoteNode, its own Notifier thread, the sim's background
pump) for the "independent master" must-show, and a scripted raw-frame master on a second
virtual bus in lockstep with ``SimulatedCart.pump()`` (no threads, deterministic) for
timing, heartbeats, modes, faults and malformed frames. Every wait is bounded; nothing
sleeps for physics (simulated time advances one period per SYNC).
"""

from __future__ import annotations

import random
import struct
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest

from dmcd.drives.cia402 import State, decode
from dmcd.drives.direct import DirectDrives
from dmcd.drives.eds import eds_path
from dmcd.plant import CartParams
from dmcd.sim import SimDriveConfig, SimulatedCart, cst_torque_nm, current_mode_torque_nm

PERIOD_S = 0.001
X0_M = 0.05
MASTER_ID = 0x20
TPDO1 = struct.Struct("<Hih")  # statusword, position actual, torque actual
RPDO1 = struct.Struct("<Hh")  # controlword, target torque (‰) or current setting (mA)


def _channel() -> str:
    return f"dmcd-sim-{uuid.uuid4()}"


class SdoAbort(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class RawMaster:
    """A scripted master: raw frames on its own virtual bus, the sim pumped in between."""

    def __init__(self, channel: str, sim_bus: can.BusABC, **kwargs: object) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.sim = SimulatedCart(sim_bus, CartParams(), X0_M, PERIOD_S, **kwargs)  # type: ignore[arg-type]
        self.log: list[can.Message] = []

    def send(self, cob: int, data: bytes = b"", **kwargs: object) -> None:
        kwargs.setdefault("is_extended_id", False)
        self.bus.send(can.Message(arbitration_id=cob, data=data, **kwargs))  # type: ignore[arg-type]

    def drain(self) -> list[can.Message]:
        """Pump the sim, then every frame it sent (all already queued: pump is synchronous)."""
        self.sim.pump()
        frames = []
        while (msg := self.bus.recv(0.0)) is not None:
            frames.append(msg)
        self.log.extend(frames)
        return frames

    def _sdo(self, node: int, request: bytes) -> bytes:
        self.send(0x600 + node, request)
        for msg in self.drain():
            if msg.arbitration_id == 0x580 + node:
                if msg.data[0] == 0x80:
                    raise SdoAbort(struct.unpack_from("<I", msg.data, 4)[0])
                return bytes(msg.data)
        raise AssertionError(f"no SDO answer from node {node}")

    def write(self, node: int, index: int, sub: int, value: int, size: int) -> None:
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        raw = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little").ljust(4, b"\0")
        answer = self._sdo(node, struct.pack("<BHB", cmd, index, sub) + raw)
        assert answer[0] == 0x60

    def read(self, node: int, index: int, sub: int = 0, signed: bool = False) -> int:
        answer = self._sdo(node, struct.pack("<BHB4x", 0x40, index, sub))
        size = 4 - ((answer[0] >> 2) & 3)
        return int.from_bytes(answer[4 : 4 + size], "little", signed=signed)

    def nmt(self, command: int, node: int = 0) -> list[can.Message]:
        self.send(0x000, bytes((command, node)))
        return self.drain()

    def sync(self) -> list[can.Message]:
        self.send(0x080)
        return self.drain()

    def configure(self, node: int, mode: int = 10) -> None:
        """What a master does over SDO: one TPDO (sw, pos, torque), one RPDO (cw, target)."""
        self.nmt(0x80, node)
        for n in range(4):  # disable every PDO first (defaults map the controlword 4×)
            self.write(node, 0x1400 + n, 1, 0x80000200 + 0x100 * n + node, 4)
            self.write(node, 0x1800 + n, 1, 0x80000180 + 0x100 * n + node, 4)
        self.write(node, 0x1A00, 0, 0, 1)
        for sub, word in enumerate((0x60410010, 0x60640020, 0x60770010), start=1):
            self.write(node, 0x1A00, sub, word, 4)
        self.write(node, 0x1A00, 0, 3, 1)
        self.write(node, 0x1800, 2, 1, 1)
        self.write(node, 0x1800, 1, 0x180 + node, 4)
        target = 0x60710010 if mode == 10 else 0x20300010
        self.write(node, 0x1600, 0, 0, 1)
        self.write(node, 0x1600, 1, 0x60400010, 4)
        self.write(node, 0x1600, 2, target, 4)
        self.write(node, 0x1600, 0, 2, 1)
        self.write(node, 0x1400, 2, 1, 1)
        self.write(node, 0x1400, 1, 0x200 + node, 4)
        self.write(node, 0x6060, 0, mode, 1)
        self.write(node, 0x6072, 0, 2000, 2)

    def enable_by_sdo(self, node: int) -> None:
        for cw in (0x06, 0x07, 0x0F):
            self.write(node, 0x6040, 0, cw, 2)
        assert decode(self.read(node, 0x6041)) == State.OPERATION_ENABLED

    def close(self) -> None:
        self.sim.close()
        self.bus.shutdown()


@pytest.fixture
def sim_bus() -> Iterator[tuple[str, can.BusABC]]:
    channel = _channel()
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    yield channel, bus
    bus.shutdown()


@pytest.fixture
def master(sim_bus: tuple[str, can.BusABC]) -> Iterator[RawMaster]:
    m = RawMaster(*sim_bus)
    yield m
    m.close()


def _by_cob(frames: list[can.Message], cob: int) -> list[can.Message]:
    return [f for f in frames if f.arbitration_id == cob]


def _emcy_codes(frames: list[can.Message], node: int) -> list[int]:
    return [struct.unpack_from("<H", f.data)[0] for f in _by_cob(frames, 0x80 + node)]


# ---------------------------------------------------------------- independent master


@pytest.fixture
def canopen_master(
    sim_bus: tuple[str, can.BusABC],
) -> Iterator[tuple[canopen.Network, canopen.RemoteNode, SimulatedCart]]:
    channel, bus = sim_bus
    sim = SimulatedCart(bus, CartParams(), X0_M, PERIOD_S)
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05  # its reader thread polls this often: a quick disconnect
    net.connect(interface="virtual", channel=channel)
    node = canopen.RemoteNode(1, str(eds_path()))
    net.add_node(node)
    sim.start_thread()
    try:
        yield net, node, sim
    finally:
        sim.close()
        net.disconnect()


def _wait_tpdo(net: canopen.Network, pdo: canopen.pdo.base.Map) -> None:
    """SYNC until the TPDO arrives (a TPDO racing ahead of the wait would be missed)."""
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        net.sync.transmit()
        if pdo.wait_for_reception(timeout=0.1) is not None:
            return
    raise AssertionError("TPDO not received within 2 s")


def test_canopen_remote_node_reads_identity_remaps_tpdo_and_walks_cia402(
    canopen_master: tuple[canopen.Network, canopen.RemoteNode, SimulatedCart],
) -> None:
    net, node, sim = canopen_master
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo[0x1018][1].raw == 0xFB
    assert node.sdo[0x1018][4].raw == 0x10000001  # serial = base + node id

    node.tpdo.read()  # type: ignore[no-untyped-call]
    node.tpdo[2].clear()
    node.tpdo[2].add_variable(0x6041)
    node.tpdo[2].add_variable(0x6064)
    node.tpdo[2].trans_type = 1
    node.tpdo[2].enabled = True
    node.tpdo.save()  # type: ignore[no-untyped-call]
    assert node.sdo[0x1A01][0].raw == 2
    node.sdo[0x6060].raw = 10
    node.nmt.state = "OPERATIONAL"

    _wait_tpdo(net, node.tpdo[2])
    assert decode(node.tpdo[2]["Statusword"].raw) == State.SWITCH_ON_DISABLED
    assert node.tpdo[2]["Position actual value"].raw == sim.cart.encoder_counts()[0]

    expected = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED)
    for cw, state in zip((0x06, 0x07, 0x0F), expected, strict=True):
        node.sdo[0x6040].raw = cw
        assert decode(node.sdo[0x6041].raw) == state
    _wait_tpdo(net, node.tpdo[2])
    assert decode(node.tpdo[2]["Statusword"].raw) == State.OPERATION_ENABLED

    with pytest.raises(canopen.SdoAbortedError) as refused:
        node.sdo[0x6060].raw = -3  # modes change only outside operation enabled
    assert refused.value.code == 0x08000022

    node.sdo[0x6040].raw = 0x02  # quick stop
    assert decode(node.sdo[0x6041].raw) == State.QUICK_STOP_ACTIVE
    _wait_tpdo(net, node.tpdo[2])  # at rest: the quick stop completes at the next SYNC
    assert decode(node.sdo[0x6041].raw) == State.SWITCH_ON_DISABLED

    for cw in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = cw
    node.sdo[0x6071].raw = 3200  # 0.8 N·m > the 0.75 N·m hard limit: overcurrent
    assert decode(node.sdo[0x6041].raw) == State.FAULT
    # the EMCY went out before the SDO answer, so canopen has already logged it
    assert [e.code for e in node.emcy.log] == [0x2310]
    assert node.sdo[0x603F].raw == 0x2310
    node.sdo[0x6071].raw = 0
    node.sdo[0x6040].raw = 0x00
    node.sdo[0x6040].raw = 0x80  # fault reset: rising edge of bit 7
    assert decode(node.sdo[0x6041].raw) == State.SWITCH_ON_DISABLED
    assert node.sdo[0x1001].raw == 0
    assert [e.code for e in node.emcy.log] == [0x2310, 0x0000]  # 0: error reset
    assert sim.handler_errors == 0


# ---------------------------------------------------------------- lockstep and timing


def _torques(n: int) -> list[tuple[int, int]]:
    rng = random.Random(7)
    return [(rng.randint(-1500, 1500), rng.randint(-1500, 1500)) for _ in range(n)]


def _lockstep_run(torques: list[tuple[int, int]]) -> tuple[list[bytes], SimulatedCart, list[float]]:
    channel = _channel()
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    m = RawMaster(channel, bus)
    try:
        for node in (1, 2):
            m.configure(node)
        m.nmt(0x01)
        payloads: list[bytes] = []
        stamps: list[float] = []
        for k, (ta, tb) in enumerate(torques):
            frames = m.sync()
            for node in (1, 2):
                (tpdo,) = _by_cob(frames, 0x180 + node)
                payloads.append(bytes(tpdo.data))
                stamps.append(tpdo.timestamp)
            cw = (0x06, 0x07)[k] if k < 2 else 0x0F
            m.send(0x201, RPDO1.pack(cw, ta if k >= 3 else 0))
            m.send(0x202, RPDO1.pack(cw, tb if k >= 3 else 0))
        assert m.sim.unknown_frames == m.sim.handler_errors == 0
        return payloads, m.sim, stamps
    finally:
        m.close()
        bus.shutdown()


def _state(sim_or_cart: object) -> tuple[float, ...]:
    c = sim_or_cart
    return tuple(getattr(c, k) for k in ("x_m", "v_m_s", "y_a_m", "y_b_m", "w_a_m_s", "w_b_m_s"))


def test_lockstep_is_bit_identical_and_matches_the_direct_backend() -> None:
    torques = _torques(250)
    payloads, sim, stamps = _lockstep_run(torques)
    again, _, _ = _lockstep_run(torques)
    assert payloads == again
    assert stamps == [k * PERIOD_S for k in range(len(torques)) for _ in (1, 2)]

    direct = DirectDrives(CartParams(), X0_M, PERIOD_S, delay_cycles=1)
    rated_mnm = 250
    for k, (ta, tb) in enumerate(torques):
        fb = direct.sync(k * PERIOD_S)
        for i, counts in enumerate((fb.counts_a, fb.counts_b)):
            sw, pos, _ = TPDO1.unpack(payloads[2 * k + i])
            assert pos == counts, f"cycle {k} drive {i}"
            # cw 0x0F is applied at SYNC 3: operation enabled from the TPDO of SYNC 4 on
            assert (decode(sw) == State.OPERATION_ENABLED) == (k >= 4)
        on = k >= 3
        direct.command(
            cst_torque_nm(ta, rated_mnm) if on else 0.0, cst_torque_nm(tb, rated_mnm) if on else 0.0
        )
    assert sim.cart.x_m != X0_M  # it moved
    assert _state(sim.cart) == _state(direct.cart)


def test_a_torque_written_after_sync_k_acts_from_sync_k_plus_1(master: RawMaster) -> None:
    master.configure(1)
    master.nmt(0x01, 1)
    for cw in (0x06, 0x07, 0x0F):
        master.sync()
        master.send(0x201, RPDO1.pack(cw, 0))
    master.sync()
    drive = master.sim.drives[0]
    assert drive.state == State.OPERATION_ENABLED and drive.torque_nm == 0.0
    master.send(0x201, RPDO1.pack(0x0F, 800))
    master.drain()
    assert drive.torque_nm == 0.0  # received, not yet applied
    frames = master.sync()
    assert drive.torque_nm == cst_torque_nm(800, 250) == pytest.approx(0.2)
    sw, _, torque_actual = TPDO1.unpack(_by_cob(frames, 0x181)[0].data)
    assert decode(sw) == State.OPERATION_ENABLED
    assert torque_actual == 0  # the TPDO was latched before the RPDO took effect
    frames = master.sync()
    assert TPDO1.unpack(_by_cob(frames, 0x181)[0].data)[2] == 800


# ---------------------------------------------------------------- heartbeat


def test_boot_up_frames_at_start(master: RawMaster) -> None:
    boot = [f for f in master.drain() if f.arbitration_id in (0x701, 0x702)]
    assert [(f.arbitration_id, bytes(f.data), f.timestamp) for f in boot] == [
        (0x701, b"\x00", 0.0),
        (0x702, b"\x00", 0.0),
    ]
    assert {d.nmt_state for d in master.sim.drives} == {0x7F}  # pre-operational


def test_heartbeat_producer_runs_in_simulated_time(master: RawMaster) -> None:
    master.write(1, 0x1017, 0, 10, 2)
    frames = [f for _ in range(101) for f in master.sync()]  # t = 0 .. 100 ms
    beats = _by_cob(frames, 0x701)
    assert [b.timestamp for b in beats] == pytest.approx([0.01 * i for i in range(1, 11)])
    assert {bytes(b.data) for b in beats} == {b"\x7f"}  # pre-operational
    assert not _by_cob(frames, 0x702)  # node 2 has no producer time


@pytest.mark.parametrize(
    ("option", "reaction"),
    [(1, State.FAULT), (2, State.SWITCH_ON_DISABLED), (3, State.QUICK_STOP_ACTIVE)],
    ids=["fault", "disable-voltage", "quick-stop"],
)
def test_heartbeat_consumer_timeout_applies_abort_connection_option(
    master: RawMaster, option: int, reaction: State
) -> None:
    m = master
    m.write(1, 0x1016, 1, (MASTER_ID << 16) | 50, 4)
    m.write(1, 0x6007, 0, option, 2)
    m.write(1, 0x6060, 0, 10, 1)
    m.enable_by_sdo(1)
    m.write(1, 0x6071, 0, 400, 2)
    drive = m.sim.drives[0]
    assert drive.torque_nm == pytest.approx(0.1)
    frames: list[can.Message] = []
    for k in range(200):
        if k <= 100 and k % 20 == 0:  # the master's heartbeat, then silence after t = 100 ms
            m.send(0x700 + MASTER_ID, b"\x05")
        frames += m.sync()
        if _emcy_codes(frames, 1):
            break
    assert _emcy_codes(frames, 1) == [0x8130]
    # the last heartbeat came after SYNC 99 (t = 99 ms): 150 ms is the first tick > 50 ms later
    assert m.sim.clock.time_s == pytest.approx(0.150)
    assert drive.torque_nm == 0.0
    assert decode(m.read(1, 0x6041)) == reaction
    assert m.read(1, 0x1001) & 0x10  # communication error
    if reaction == State.QUICK_STOP_ACTIVE:  # the ramp ends once the motor has stopped
        for _ in range(1500):
            m.sync()
            if drive.state != State.QUICK_STOP_ACTIVE:
                break
        assert drive.state == State.SWITCH_ON_DISABLED
    if reaction == State.FAULT:
        m.write(1, 0x6040, 0, 0x00, 2)
        m.write(1, 0x6040, 0, 0x80, 2)
        assert decode(m.read(1, 0x6041)) == State.FAULT  # refused until reset communication
    frames = m.nmt(0x82, 1)
    assert [bytes(f.data) for f in _by_cob(frames, 0x701)] == [b"\x00"]  # boot-up
    assert m.read(1, 0x1016, 1) == 0  # communication objects back to defaults
    m.write(1, 0x6040, 0, 0x00, 2)
    m.write(1, 0x6040, 0, 0x80, 2)
    assert decode(m.read(1, 0x6041)) == State.SWITCH_ON_DISABLED
    m.enable_by_sdo(1)  # the node is back


# ---------------------------------------------------------------- modes and limits


def test_cst_and_current_mode_torques_and_mode_rules(master: RawMaster) -> None:
    m = master
    drive = m.sim.drives[0]
    with pytest.raises(SdoAbort) as bad_mode:
        m.write(1, 0x6060, 0, 3, 1)  # profile velocity: not simulated
    assert bad_mode.value.code == 0x06090030
    m.write(1, 0x6060, 0, -3, 1)
    assert m.read(1, 0x6061, signed=True) == -3
    m.enable_by_sdo(1)
    m.write(1, 0x2030, 0, 2000, 2)  # mA
    assert drive.torque_nm == current_mode_torque_nm(2000, 50_000) == pytest.approx(0.1)
    assert m.read(1, 0x6078, signed=True) == 2000
    assert m.read(1, 0x6077, signed=True) == 400
    with pytest.raises(SdoAbort) as refused:
        m.write(1, 0x6060, 0, 10, 1)
    assert refused.value.code == 0x08000022
    m.write(1, 0x6040, 0, 0x07, 2)  # disable operation: torque off
    assert drive.torque_nm == 0.0
    m.write(1, 0x6060, 0, 10, 1)
    m.write(1, 0x6071, 0, -600, 2)  # ‰ of rated, before enabling: no torque yet
    assert drive.torque_nm == 0.0
    m.write(1, 0x6040, 0, 0x0F, 2)
    assert drive.torque_nm == cst_torque_nm(-600, 250) == pytest.approx(-0.15)
    m.write(1, 0x6072, 0, 500, 2)  # max torque 500 ‰: clipped, internal limit bit
    assert drive.torque_nm == pytest.approx(-0.125)
    assert m.read(1, 0x6041) & 0x0800
    assert m.read(1, 0x6077, signed=True) == -500
    m.write(1, 0x6071, 0, -3100, 2)  # beyond the 0.75 N·m hard limit: overcurrent
    assert decode(m.read(1, 0x6041)) == State.FAULT
    assert _emcy_codes(m.log, 1) == [0x2310]
    assert drive.torque_nm == 0.0
    assert m.read(1, 0x1003, 0) == 1 and m.read(1, 0x1003, 1) == 0x2310


def test_pdo_mapping_is_checked_like_a_real_drive(master: RawMaster) -> None:
    m = master
    with pytest.raises(SdoAbort) as valid:
        m.write(1, 0x1A00, 0, 0, 1)  # mapping while the PDO is valid
    assert valid.value.code == 0x08000022
    m.write(1, 0x1800, 1, 0x80000181, 4)
    m.write(1, 0x1A00, 0, 0, 1)
    m.write(1, 0x1A00, 1, 0x20270010, 4)  # current averaged: not PDO-mappable in the EDS
    with pytest.raises(SdoAbort) as unmappable:
        m.write(1, 0x1A00, 0, 1, 1)
    assert unmappable.value.code == 0x06040041
    for sub in (1, 2, 3):
        m.write(1, 0x1A00, sub, 0x60640020, 4)
    with pytest.raises(SdoAbort) as too_long:
        m.write(1, 0x1A00, 0, 3, 1)  # 96 bits
    assert too_long.value.code == 0x06040042
    with pytest.raises(SdoAbort):
        m.write(1, 0x1600, 0, 0, 1)  # the RPDO is valid (EDS default): refused


# ---------------------------------------------------------------- fault injection


@pytest.fixture
def running(master: RawMaster) -> RawMaster:
    """Node 1 configured, operational, enabled, pushing with 0.2 N·m (the motor moves)."""
    master.configure(1)
    master.nmt(0x01, 1)
    for cw in (0x06, 0x07, 0x0F, 0x0F):
        master.sync()
        master.send(0x201, RPDO1.pack(cw, 800))
    master.sync()
    return master


def _positions(m: RawMaster, n: int) -> list[int | None]:
    out: list[int | None] = []
    for _ in range(n):
        tpdos = _by_cob(m.sync(), 0x181)
        out.append(TPDO1.unpack(tpdos[0].data)[1] if tpdos else None)
    return out


def test_fault_injection_drop_and_delay_tpdos(running: RawMaster) -> None:
    drive = running.sim.drives[0]
    drive.faults.drop_tpdos = 3
    assert _positions(running, 4)[:3] == [None, None, None]
    assert drive.dropped_tpdos == 3
    drive.faults.delay_tpdo_syncs = 2
    latched = []
    seen = []
    for _ in range(6):
        seen.append(_positions(running, 1)[0])
        latched.append(drive.position_counts)
    assert seen[:2] == [None, None]
    assert seen[2:] == latched[:4]  # each one two SYNCs late, with its stale data
    assert len(set(latched)) > 1  # and the motor really moves


def test_fault_injection_freeze_and_jump_encoder(running: RawMaster) -> None:
    drive = running.sim.drives[0]
    drive.faults.freeze_encoder = True
    frozen = _positions(running, 5)
    assert len(set(frozen)) == 1 and running.sim.cart.encoder_counts()[0] != frozen[0]
    drive.faults.freeze_encoder = False
    drive.jump_encoder(1000)
    (pos,) = _positions(running, 1)
    assert pos == running.sim.cart.encoder_counts()[0] + 1000


def test_fault_injection_drive_fault_and_reboot(running: RawMaster) -> None:
    m = running
    drive = m.sim.drives[0]
    drive.raise_fault(0x4210)  # over-temperature
    frames = m.sync()
    assert _emcy_codes(m.log, 1) == [0x4210]
    assert _by_cob(m.log, 0x81)[0].data[2] == 0x09  # error register: generic + temperature
    assert decode(TPDO1.unpack(_by_cob(frames, 0x181)[0].data)[0]) == State.FAULT
    assert drive.torque_nm == 0.0
    assert m.read(1, 0x603F) == 0x4210 and m.read(1, 0x1003, 1) == 0x4210

    drive.reboot()
    frames = m.drain() + m.sync()
    assert [bytes(f.data) for f in _by_cob(frames, 0x701)] == [b"\x00"]  # boot-up
    assert not _by_cob(frames, 0x181)  # pre-operational, and TPDO1 back to its default
    assert m.read(1, 0x1A00, 0) == 1 and m.read(1, 0x1800, 2) == 255
    assert decode(m.read(1, 0x6041)) == State.SWITCH_ON_DISABLED
    assert m.read(1, 0x1001) == 0 and m.read(1, 0x1003, 0) == 0
    assert m.read(1, 0x6410, 6) == 50_000  # the drive's own data is written again


def test_fault_injection_drive_fault_frames_and_reset(running: RawMaster) -> None:
    m = running
    drive = m.sim.drives[0]
    drive.raise_fault(0x2310)
    frames = m.drain()
    assert [bytes(f.data) for f in _by_cob(frames, 0x81)] == [struct.pack("<HB5x", 0x2310, 0x03)]
    assert drive.state == State.FAULT and drive.torque_nm == 0.0
    assert m.read(1, 0x1001) == 0x03  # generic + current
    m.send(0x201, RPDO1.pack(0x00, 0))
    m.sync()
    m.send(0x201, RPDO1.pack(0x80, 0))  # fault reset: rising edge of bit 7
    frames = m.sync()
    assert _emcy_codes(frames, 1) == [0x0000]  # error reset
    assert decode(TPDO1.unpack(_by_cob(m.sync(), 0x181)[0].data)[0]) == State.SWITCH_ON_DISABLED


def test_fault_injection_delay_back_to_zero_flushes_in_order(running: RawMaster) -> None:
    drive = running.sim.drives[0]
    drive.faults.delay_tpdo_syncs = 2
    latched = []
    for _ in range(3):
        running.sync()
        latched.append(drive.position_counts)
    drive.faults.delay_tpdo_syncs = 0
    frames = running.sync()
    latched.append(drive.position_counts)
    # SYNC 1's TPDO went out at SYNC 3; SYNC 2's and 3's now, then the fresh one
    assert [TPDO1.unpack(f.data)[1] for f in _by_cob(frames, 0x181)] == latched[1:]


def test_fault_injection_encoder_offset_wraps_at_int32(running: RawMaster) -> None:
    drive = running.sim.drives[0]
    drive.faults.encoder_offset_counts = 1 << 31
    (pos,) = _positions(running, 1)
    counts = running.sim.cart.encoder_counts()[0]
    assert pos == counts - (1 << 31)  # counts + 2**31 wrapped into int32
    assert pos == running.read(1, 0x6064, signed=True)


def test_fault_injection_mute_heartbeat(running: RawMaster) -> None:
    """The producer heartbeat stops, its schedule runs on; TPDOs and boot-up go on."""
    m = running
    drive = m.sim.drives[0]
    m.write(1, 0x1017, 0, 10, 2)  # from t = t0: beats at t0 + 10 ms, + 20 ms, ...
    t0 = m.sim.clock.time_s

    def beats_and_tpdos(n: int) -> tuple[list[float], int]:
        frames = [f for _ in range(n) for f in m.sync()]
        beats = _by_cob(frames, 0x701)
        assert all(bytes(f.data) == b"\x05" for f in beats)  # operational
        return [round(f.timestamp - t0, 6) for f in beats], len(_by_cob(frames, 0x181))

    assert beats_and_tpdos(20) == ([0.01, 0.02], 20)
    drive.faults.mute_heartbeat = True
    assert beats_and_tpdos(25) == ([], 25)  # 25 SYNCs, 25 TPDOs, no heartbeat
    drive.faults.mute_heartbeat = False
    assert beats_and_tpdos(10) == ([0.05], 10)  # back on the beat
    drive.faults.mute_heartbeat = True
    drive.reboot()
    assert [bytes(f.data) for f in _by_cob(m.drain(), 0x701)] == [b"\x00"]  # boot-up


def test_fault_injection_ignored_sdo_write_is_confirmed_but_not_applied(master: RawMaster) -> None:
    m = master
    drive = m.sim.drives[0]
    drive.faults.ignore_sdo_writes = frozenset({(0x1016, 1), (0x1017, 0)})
    m.write(1, 0x1016, 1, (MASTER_ID << 16) | 100, 4)  # confirmed (0x60)
    m.write(1, 0x1017, 0, 10, 2)
    assert m.read(1, 0x1016, 1) == 0 and m.read(1, 0x1017) == 0
    assert drive.watches == () and drive.hb_period_ns == 0
    assert drive.ignored_sdo_writes == 2
    with pytest.raises(SdoAbort) as wrong_length:
        m.write(1, 0x1017, 0, 10, 4)  # canopen's own checks still apply
    assert wrong_length.value.code == 0x06070010
    m.write(1, 0x6007, 0, 2, 2)  # not listed: applied
    assert drive.abort_option == 2
    drive.faults.ignore_sdo_writes = frozenset()
    m.write(1, 0x1017, 0, 10, 2)
    assert m.read(1, 0x1017) == 10


@pytest.mark.parametrize("absolute", [False, True], ids=["incremental", "absolute"])
def test_reboot_is_a_power_cycle(sim_bus: tuple[str, can.BusABC], absolute: bool) -> None:
    m = RawMaster(*sim_bus, config=SimDriveConfig(absolute_encoder=absolute))
    try:
        m.configure(1)
        m.write(1, 0x1016, 1, (MASTER_ID << 16) | 50, 4)
        m.write(1, 0x1017, 0, 10, 2)
        m.write(1, 0x6007, 0, 3, 2)
        m.nmt(0x01, 1)
        for cw in (0x06, 0x07, 0x0F, 0x0F):
            m.sync()
            m.send(0x201, RPDO1.pack(cw, 800))
        for _ in range(20):
            m.sync()
        drive = m.sim.drives[0]
        assert drive.torque_nm > 0.0 and m.sim.cart.encoder_counts()[0] != 0
        before = drive.position_counts

        drive.reboot()
        assert [(f.arbitration_id, bytes(f.data)) for f in m.drain()] == [(0x701, b"\x00")]
        assert drive.torque_nm == 0.0 and drive.nmt_state == 0x7F
        assert decode(m.read(1, 0x6041)) == State.SWITCH_ON_DISABLED
        # the object dictionary as on power-up (the EDS defaults)
        assert m.read(1, 0x1016, 1) == 0 and m.read(1, 0x1017) == 0
        assert m.read(1, 0x6007) == 1 and m.read(1, 0x6060) == 0
        assert m.read(1, 0x1A00, 0) == 1 and m.read(1, 0x1800, 2) == 255
        assert m.read(1, 0x1600, 0) == 1 and m.read(1, 0x1400, 2) == 255
        assert m.read(1, 0x6064, signed=True) == (before if absolute else 0)
        # pre-operational: no TPDO on SYNC, RPDOs ignored, and no heartbeat any more
        m.send(0x201, RPDO1.pack(0x06, 0))
        frames = [f for _ in range(30) for f in m.sync()]
        assert not _by_cob(frames, 0x181) and not _by_cob(frames, 0x701)
        assert drive.ignored_pdos == 1 and drive.state == State.SWITCH_ON_DISABLED
        now = m.sim.cart.encoder_counts()[0]
        assert now != before  # the motor coasted on after the torque went off
        # incremental: counted from 0 where the drive rebooted; absolute: the plant's count
        assert m.read(1, 0x6064, signed=True) == (now if absolute else now - before)
        # NMT start alone does not bring TPDO1 back: its default is event-driven
        m.nmt(0x01, 1)
        assert not _by_cob(m.sync(), 0x181)
        m.configure(1)  # the master's set-up, again
        m.nmt(0x01, 1)
        assert _by_cob(m.sync(), 0x181)
    finally:
        m.close()


def test_reset_communication_needs_the_set_up_written_again(running: RawMaster) -> None:
    """Nothing is stored (the EDS has no 0x1010): NMT reset communication puts the
    communication area back to the EDS defaults. The CiA 402 state and the torque
    acting stay; the master must write the PDOs and the heartbeats again."""
    m = running
    drive = m.sim.drives[0]
    m.write(1, 0x1016, 1, (MASTER_ID << 16) | 50, 4)
    m.write(1, 0x1017, 0, 10, 2)
    m.write(1, 0x6007, 0, 2, 2)
    torque = drive.torque_nm
    frames = m.nmt(0x82, 1)
    assert [(f.arbitration_id, bytes(f.data)) for f in frames] == [(0x701, b"\x00")]
    assert drive.state == State.OPERATION_ENABLED and drive.torque_nm == torque
    assert m.read(1, 0x1016, 1) == 0 and m.read(1, 0x1017) == 0
    assert m.read(1, 0x1A00, 0) == 1 and m.read(1, 0x1600, 0) == 1
    assert m.read(1, 0x6007) == 2 and m.read(1, 0x6060) == 10  # application area: kept
    m.nmt(0x01, 1)
    frames = [f for _ in range(100) for f in m.sync()]  # the master silent for 100 ms
    assert not _by_cob(frames, 0x181) and not _by_cob(frames, 0x701)  # no TPDO, no beat
    assert not _emcy_codes(frames, 1)  # nothing watches the master any more
    with pytest.raises(SdoAbort):
        m.configure(1)  # the mode cannot change while Operation enabled...
    m.write(1, 0x6040, 0, 0x00, 2)  # ...so the set-up starts with the power stage off
    m.configure(1)
    m.write(1, 0x1016, 1, (MASTER_ID << 16) | 50, 4)
    m.write(1, 0x1017, 0, 10, 2)
    m.nmt(0x01, 1)
    assert _by_cob(m.sync(), 0x181)


@pytest.mark.parametrize(
    ("kind", "kwargs", "can_id", "data"),
    [
        ("bus_off", {}, 0x040, bytes(8)),
        ("error_passive", {}, 0x204, bytes((0, 0x20, 0, 0, 0, 0, 128, 0))),
        ("error_passive", {"tx_errors": 0, "rx_errors": 130}, 0x204,
         bytes((0, 0x10, 0, 0, 0, 0, 0, 130))),
        ("error_warning", {}, 0x204, bytes((0, 0x08, 0, 0, 0, 0, 96, 0))),
        ("error_warning", {"tx_errors": 10, "rx_errors": 100}, 0x204,
         bytes((0, 0x04, 0, 0, 0, 0, 10, 100))),
        ("error_active", {}, 0x204, bytes((0, 0x40, 0, 0, 0, 0, 0, 0))),
        ("restarted", {}, 0x100, bytes(8)),
    ],
)  # fmt: skip
def test_injected_error_frames_are_socketcan_error_frames(
    running: RawMaster, kind: str, kwargs: dict[str, int], can_id: int, data: bytes
) -> None:
    m = running
    sent = m.sim.inject_error_frame(kind, **kwargs)
    (frame,) = m.drain()
    assert frame.is_error_frame and not frame.is_extended_id and not frame.is_remote_frame
    assert (frame.arbitration_id, frame.dlc, bytes(frame.data)) == (can_id, 8, data)
    assert frame.timestamp == m.sim.clock.time_s and bytes(sent.data) == data
    assert not m.sim.is_bus_off and _by_cob(m.sync(), 0x181)  # only a frame: the bus works
    with pytest.raises(ValueError, match="error frame kind"):
        m.sim.inject_error_frame("bus_of")


def test_bus_off_nothing_gets_through_until_bus_on(running: RawMaster) -> None:
    m = running
    sim = m.sim
    drive = sim.drives[0]
    m.write(1, 0x1016, 1, (MASTER_ID << 16) | 50, 4)
    m.write(1, 0x1017, 0, 10, 2)
    m.write(1, 0x6007, 0, 1, 2)  # heartbeat lost: fault
    m.send(0x700 + MASTER_ID, b"\x05")  # arms the drive's watch
    m.sync()
    t0, x0 = sim.clock.time_s, sim.cart.x_m

    sim.bus_off()
    (frame,) = m.drain()
    assert frame.is_error_frame and frame.arbitration_id == 0x040
    assert sim.is_bus_off
    frames: list[can.Message] = []
    for _ in range(100):  # 100 ms: the master's SYNCs, heartbeats and RPDOs, all lost
        m.send(0x700 + MASTER_ID, b"\x05")
        m.send(0x201, RPDO1.pack(0x0F, 800))
        frames += m.sync()
    m.send(0x601, struct.pack("<BHB4x", 0x40, 0x1000, 0))
    frames += m.drain()
    assert frames == []  # no TPDO, heartbeat, EMCY or SDO answer
    assert sim.lost_frames == 301  # 100 × (heartbeat, RPDO, SYNC) + the SDO request
    assert sim.network.frames_lost == 10 + 1  # the drive's 10 heartbeats and its EMCY
    assert sim.clock.time_s == pytest.approx(t0 + 0.1)  # the drives' clocks ran on
    assert sim.cart.x_m != x0  # so did the plant, under the last torque, until...
    assert drive.state == State.FAULT and drive.torque_nm == 0.0  # ...the watch fired

    sim.bus_on()
    (frame,) = m.drain()
    assert frame.is_error_frame and frame.arbitration_id == 0x100  # restarted
    frames = m.sync()
    assert decode(TPDO1.unpack(_by_cob(frames, 0x181)[0].data)[0]) == State.FAULT
    assert m.read(1, 0x603F) == 0x8130  # what the lost EMCY said
    m.write(1, 0x6040, 0, 0x00, 2)
    m.write(1, 0x6040, 0, 0x80, 2)
    assert decode(m.read(1, 0x6041)) == State.FAULT  # refused until reset communication


# ---------------------------------------------------------------- malformed frames


def test_malformed_and_unknown_frames_are_counted_never_raised(running: RawMaster) -> None:
    m = running
    sim = m.sim
    drive = sim.drives[0]
    torque = drive.torque_nm
    m.send(0x201, b"\x0f\x00\x00")  # RPDO1 maps 4 bytes
    m.send(0x201, b"\x0f\x00\x00\x00\x00")
    m.send(0x123, b"\x01")  # nobody's COB-ID
    m.send(0x080, b"\x01\x02")  # SYNC with 2 bytes
    m.send(0x000, b"\x01")  # NMT with 1 byte
    m.send(0x000, b"\x55\x01")  # unknown NMT command
    m.send(0x601, b"\x40\x00\x10")  # short SDO request
    m.send(0x201, b"\x0f\x00\x00\x00", is_extended_id=True)
    m.send(0x201, b"", is_remote_frame=True)
    frames = m.drain()
    assert not _by_cob(frames, 0x581)
    assert drive.malformed_frames == 3  # two RPDO lengths, one SDO
    assert sim.unknown_frames == 1
    assert sim.malformed_frames == 3  # SYNC, NMT length, NMT command
    assert sim.ignored_frames == 2
    assert sim.handler_errors == 0
    m.sync()
    assert drive.torque_nm == torque and drive.state == State.OPERATION_ENABLED
    assert m.read(1, 0x1000) == 0x00020192  # still answering


def test_nmt_stopped_and_pre_operational_stop_the_pdos(running: RawMaster) -> None:
    m = running
    m.nmt(0x02, 1)
    m.send(0x201, RPDO1.pack(0x0F, 0))
    frames = m.sync()
    assert not _by_cob(frames, 0x181) and m.sim.drives[0].ignored_pdos == 1
    m.nmt(0x01, 1)
    assert _by_cob(m.sync(), 0x181)
    m.nmt(0x80, 1)
    assert not _by_cob(m.sync(), 0x181)


def test_event_driven_rpdos_apply_at_once(master: RawMaster) -> None:
    """The EDS defaults: RPDO1 = controlword, RPDO3 = controlword + target torque, both
    of type 255, so they act without a SYNC (over the period in which they arrive)."""
    m = master
    m.write(1, 0x6060, 0, 10, 1)
    m.nmt(0x01, 1)
    drive = m.sim.drives[0]
    for cw, state in ((0x06, State.READY_TO_SWITCH_ON), (0x07, State.SWITCHED_ON)):
        m.send(0x201, struct.pack("<H", cw))
        m.drain()
        assert drive.state == state
    m.send(0x401, struct.pack("<Hh", 0x0F, 200))
    m.drain()
    assert drive.state == State.OPERATION_ENABLED
    assert drive.torque_nm == cst_torque_nm(200, 250)
    frames = m.nmt(0x81, 1)  # reset node: everything back, torque off
    assert [bytes(f.data) for f in _by_cob(frames, 0x701)] == [b"\x00"]
    assert decode(m.read(1, 0x6041)) == State.SWITCH_ON_DISABLED
    assert drive.torque_nm == 0.0 and m.read(1, 0x6060) == 0


def test_config_validation() -> None:
    from dmcd.errors import ConfigError

    with pytest.raises(ConfigError, match="rated_torque_nm"):
        SimDriveConfig(rated_torque_nm=0.0)
    bus = can.Bus(interface="virtual", channel=_channel())
    try:
        with pytest.raises(ConfigError, match="node_ids"):
            SimulatedCart(bus, CartParams(), 0.0, PERIOD_S, node_ids=(1, 1))
        with pytest.raises(ConfigError, match="period_s"):
            SimulatedCart(bus, CartParams(), 0.0, -1.0)
    finally:
        bus.shutdown()


# -- statusword bit 12 and polarity --------------------------------------------------------


def test_bit_12_drive_follows_the_command_value_in_cst_only(running: RawMaster) -> None:
    """CiA 402, cyclic synchronous modes: bit 12 set in Operation enabled while the drive
    follows the master's target, clear otherwise; maxon's current mode does not have it."""
    m, drive = running, running.sim.drives[0]
    assert decode(drive.statusword) == State.OPERATION_ENABLED
    assert drive.statusword & 0x1000 and drive.torque_nm == pytest.approx(0.2)
    drive.faults.not_following = True  # a halt input, a safety function
    tpdo = _by_cob(m.sync(), 0x181)[0]
    status = TPDO1.unpack(tpdo.data)[0]
    assert decode(status) == State.OPERATION_ENABLED and not status & 0x1000
    assert drive.torque_nm == 0.0  # it does not follow: no torque
    drive.faults.not_following = False
    m.send(0x201, RPDO1.pack(0x0F, 800))
    status = TPDO1.unpack(_by_cob(m.sync(), 0x181)[0].data)[0]
    assert status & 0x1000 and drive.torque_nm == pytest.approx(0.2)
    m.send(0x201, RPDO1.pack(0x07, 0))  # disable operation: switched on, no bit 12
    m.sync()
    status = TPDO1.unpack(_by_cob(m.sync(), 0x181)[0].data)[0]
    assert decode(status) == State.SWITCHED_ON and not status & 0x1000


def test_bit_12_is_not_set_in_current_mode(master: RawMaster) -> None:
    master.write(1, 0x6060, 0, -3, 1)
    master.enable_by_sdo(1)
    assert not master.read(1, 0x6041) & 0x1000


def test_a_mirrored_motor_with_polarity_reversed_behaves_as_an_unmirrored_one(
    sim_bus: tuple[str, can.BusABC],
) -> None:
    """Motor a mounted mirror-wise: its counts and its torque run against the cart's
    direction until 0x607E = 0xC0, then both drives read and push alike."""
    m = RawMaster(*sim_bus, mirrored=(True, False))
    try:
        a, b = m.sim.drives
        counts = m.sim.cart.encoder_counts()
        assert a.position_counts == -counts[0] and b.position_counts == counts[1]
        with pytest.raises(SdoAbort) as half:
            m.write(1, 0x607E, 0, 0x40, 1)  # velocity reversed alone: refused
        assert half.value.code == 0x06090030
        m.write(1, 0x607E, 0, 0xC0, 1)
        assert a.position_counts == counts[0]
        for node in (1, 2):
            m.write(node, 0x6060, 0, 10, 1)  # CST
            m.enable_by_sdo(node)
            m.write(node, 0x6071, 0, 400, 2)
        assert a.torque_nm == b.torque_nm == pytest.approx(0.1)  # on the plant, same way
        assert m.read(1, 0x6077, signed=True) == m.read(2, 0x6077, signed=True) == 400
        with pytest.raises(SdoAbort) as enabled:
            m.write(1, 0x607E, 0, 0, 1)  # never while the motor is driven
        assert enabled.value.code == 0x08000022
        for _ in range(50):
            m.sync()
        assert a.position_counts == pytest.approx(b.position_counts, abs=200)
        assert a.position_counts > counts[0] + 100  # both moved the cart forwards
        assert a.velocity_rpm > 0 and b.velocity_rpm > 0
    finally:
        m.close()


def test_a_mirrored_motor_with_normal_polarity_pushes_the_other_way(
    sim_bus: tuple[str, can.BusABC],
) -> None:
    m = RawMaster(*sim_bus, mirrored=(True, False))
    try:
        a, b = m.sim.drives
        for node in (1, 2):
            m.write(node, 0x6060, 0, 10, 1)  # CST
            m.enable_by_sdo(node)
            m.write(node, 0x6071, 0, 400, 2)
        assert a.torque_nm == -b.torque_nm == pytest.approx(-0.1)
    finally:
        m.close()
