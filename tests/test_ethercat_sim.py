"""The simulated EtherCAT slaves in-process (no sockets): datagrams and working counters,
the SII EEPROM, the AL state machine, the CoE mailbox, process data and the SM watchdog,
all in lockstep time (``now_ns`` given with each frame)."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest

from dmcd.plant import CartParams
from dmcd.sim.ethercat import EthercatCart
from dmcd.sim.ethercat.datagram import (
    APRD,
    APRW,
    APWR,
    ARMW,
    BRD,
    BWR,
    FPRD,
    FPWR,
    FRMW,
    LRW,
    FrameError,
    process_payload,
)  # fmt: skip
from dmcd.sim.ethercat.sii import crc8

MS = 1_000_000


@pytest.fixture
def chain() -> Iterator[EthercatCart]:
    c = EthercatCart(CartParams(noise_std_counts=0.0), 0.0, 0.001)
    yield c
    c.close()


class Master:
    """Builds one-datagram frames and sends them through the chain at ``now_ns``."""

    def __init__(self, chain: EthercatCart) -> None:
        self.chain = chain
        self.now_ns = 0

    def dg(self, command: int, adp: int, ado: int, data: bytes) -> tuple[bytes, int]:
        body = struct.pack("<BBHHHH", command, 0x42, adp & 0xFFFF, ado, len(data), 0) + data
        payload = bytearray(struct.pack("<H", (len(body) + 2) | 0x1000) + body + b"\0\0")
        process_payload(self.chain.escs, payload, self.now_ns)
        return bytes(payload[12 : 12 + len(data)]), struct.unpack_from(
            "<H", payload, 12 + len(data)
        )[0]

    def logical(self, command: int, address: int, data: bytes) -> tuple[bytes, int]:
        return self.dg(command, address & 0xFFFF, address >> 16, data)

    def fprd(self, station: int, ado: int, n: int) -> bytes:
        data, wkc = self.dg(FPRD, station, ado, bytes(n))
        assert wkc == 1
        return data

    def fpwr(self, station: int, ado: int, data: bytes) -> int:
        return self.dg(FPWR, station, ado, data)[1]

    def frame(self, payload: bytearray) -> None:
        self.chain.process_payload(payload, self.now_ns)


def _addressed(m: Master) -> None:
    for i in range(2):
        _, wkc = m.dg(APWR, -i, 0x0010, struct.pack("<H", 0x1001 + i))
        assert wkc == 1


def test_working_counters_of_the_register_commands(chain: EthercatCart) -> None:
    m = Master(chain)
    assert m.dg(BRD, 0, 0x0000, bytes(2)) == (bytes((0x11, 0x02)), 2)  # both slaves
    assert m.dg(BWR, 0, 0x0101, b"\0")[1] == 2
    _addressed(m)
    assert m.dg(APRD, -1, 0x0010, bytes(2)) == (struct.pack("<H", 0x1002), 1)
    assert m.dg(APRD, -2, 0x0010, bytes(2))[1] == 0  # no third slave
    assert m.fprd(0x1001, 0x0010, 2) == struct.pack("<H", 0x1001)
    assert m.dg(FPRD, 0x1003, 0x0010, bytes(2))[1] == 0  # nobody has that address
    assert m.dg(APRW, 0, 0x0200, struct.pack("<H", 4)) == (bytes(2), 3)  # read +1, write +2
    assert m.fprd(0x1001, 0x0200, 2) == struct.pack("<H", 4)
    assert m.dg(FPWR, 0x1001, 0x0000, b"\x55")[1] == 1  # counted, but read-only
    assert m.fprd(0x1001, 0x0000, 1) == b"\x11"
    # DL status: port 1 of the first slave has a link, of the last one it is closed
    assert m.fprd(0x1001, 0x0110, 2)[1] & 0x0F == 0x0A
    assert m.fprd(0x1002, 0x0110, 2)[1] & 0x0F == 0x06


def test_dc_receive_times_armw_and_frmw(chain: EthercatCart) -> None:
    m = Master(chain)
    _addressed(m)
    m.now_ns = 5 * MS
    assert m.dg(BWR, 0, 0x0900, bytes(4))[1] == 2  # latch the receive times
    t0a, t1a = struct.unpack("<II", m.fprd(0x1001, 0x0900, 8))
    t0b, t1b = struct.unpack("<II", m.fprd(0x1002, 0x0900, 8))
    assert t1a - t0a == 1400 and t1b == 0  # through the second slave and back; port open
    assert (t0b - t0a) % (1 << 32) == 1_000_000 + 700  # later power-on, one hop further
    _, wkc = m.dg(ARMW, 0, 0x0910, bytes(8))  # the reference clock reads, the other writes
    assert wkc == 2
    assert m.dg(FRMW, 0x1001, 0x0910, bytes(4))[1] == 2


def test_the_sii_eeprom_is_read_through_the_esc_registers(chain: EthercatCart) -> None:
    m = Master(chain)
    _addressed(m)

    def word(address: int) -> bytes:
        assert m.fpwr(0x1001, 0x0502, struct.pack("<HI", 0x0100, address)) == 1
        status = struct.unpack("<H", m.fprd(0x1001, 0x0502, 2))[0]
        assert status & 0x8000 == 0 and status & 0x0040  # not busy, 8-byte reads
        return m.fprd(0x1001, 0x0508, 8)

    assert struct.unpack("<II", word(0x0008)) == (0xFB, 0x64400000)
    assert struct.unpack("<HHHH", word(0x0018)) == (0x1000, 128, 0x1080, 128)
    assert struct.unpack("<H", word(0x001C)[:2])[0] == 0x0004  # CoE
    config = word(0x0000) + word(0x0004)
    assert config[14] == crc8(config[:14])
    m.fpwr(0x1001, 0x0500, b"\x01")  # the EEPROM to the PDI: the master's read refused
    m.fpwr(0x1001, 0x0502, struct.pack("<HI", 0x0100, 8))
    assert struct.unpack("<H", m.fprd(0x1001, 0x0502, 2))[0] & 0x2000


def _mailboxes(m: Master, station: int) -> None:
    sms = struct.pack("<HHBBBB", 0x1000, 128, 0x26, 0, 1, 0) + struct.pack(
        "<HHBBBB", 0x1080, 128, 0x22, 0, 1, 0
    )
    assert m.fpwr(station, 0x0800, sms) == 1


def test_al_state_machine_and_its_error_codes(chain: EthercatCart) -> None:
    m = Master(chain)
    _addressed(m)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x04))  # INIT → SAFE-OP: not allowed
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x11, 0x0011)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x02))  # no acknowledge: ignored
    assert struct.unpack("<H", m.fprd(0x1001, 0x0130, 2))[0] == 0x11
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x12))  # acknowledged, but no mailbox SMs
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x11, 0x0016)
    _mailboxes(m, 0x1001)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x12))
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x02, 0)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x08))  # PRE-OP → OP: not allowed
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x12, 0x0011)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x14))  # SM2/SM3 not set up for the PDOs
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x12, 0x001D)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x13))  # BOOT
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x12, 0x0013)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x15))  # no such state
    assert struct.unpack("<HxxH", m.fprd(0x1001, 0x0130, 6)) == (0x12, 0x0012)
    m.fpwr(0x1001, 0x0120, struct.pack("<H", 0x01))  # down without acknowledge: allowed
    assert struct.unpack("<H", m.fprd(0x1001, 0x0130, 2))[0] == 0x11


def _sdo(m: Master, station: int, body: bytes, counter: int) -> bytes:
    mailbox = struct.pack("<HHBB", len(body), 0, 0, 0x03 | (counter << 4)) + body
    assert m.fpwr(station, 0x1000, mailbox.ljust(128, b"\0")) == 1
    assert m.fprd(station, 0x080D, 1)[0] & 0x08  # the answer is in SM1
    answer = m.fprd(station, 0x1080, 128)
    assert m.dg(FPRD, station, 0x1080, bytes(128))[1] == 0  # read once: empty now
    length = struct.unpack_from("<H", answer, 0)[0]
    return answer[6 : 6 + length]


def test_coe_sdo_upload_download_segmented_and_abort(chain: EthercatCart) -> None:
    m = Master(chain)
    _addressed(m)
    _mailboxes(m, 0x1002)
    m.fpwr(0x1002, 0x0120, struct.pack("<H", 0x12))
    up = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x40, 0x1018, 2, 0), 1)
    assert up[:6] == struct.pack("<HBHB", 0x3000, 0x43, 0x1018, 2)  # expedited, 4 bytes
    assert struct.unpack_from("<I", up, 6)[0] == 0x64400000
    up = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x40, 0x1008, 0, 0), 2)
    assert up[2] == 0x41 and up[10:21] == b"EPOS3 70/10"  # normal upload with its size
    up = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x40, 0x1234, 0, 0), 3)
    assert (up[1] >> 4, up[2]) == (2, 0x80)  # abort: CoE service 2, command 0x80
    assert struct.unpack_from("<I", up, 6)[0] == 0x06020000
    down = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x2F, 0x1600, 0, 0), 4)
    assert down[2] == 0x60  # expedited download: the count 0
    # a normal initiate announcing 4 bytes with none in it, then one last segment
    down = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x21, 0x1600, 1, 4), 5)
    assert down[2] == 0x60
    segment = struct.pack("<HB", 0x2000, 0x01 | (3 << 1)) + struct.pack("<I", 0x60710010)
    down = _sdo(m, 0x1002, segment + bytes(3), 6)
    assert down[2] == 0x20  # segment acknowledged, toggle 0
    up = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x40, 0x1600, 1, 0), 7)
    assert struct.unpack_from("<I", up, 6)[0] == 0x60710010
    down = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x2F, 0x1600, 0, 1), 1)
    assert down[2] == 0x60  # the count 1: checked against the dictionary
    down = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x23, 0x1600, 1, 0x60400010), 2)
    assert (down[1] >> 4, down[2]) == (2, 0x80)  # mapping entries need the count 0 first
    assert struct.unpack_from("<I", down, 6)[0] == 0x08000022
    up = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x40, 0x1C12, 1, 0), 3)
    assert up[2] == 0x4B and struct.unpack_from("<H", up, 6)[0] == 0x1600  # 2 bytes
    refused = _sdo(m, 0x1002, struct.pack("<HBHBI", 0x2000, 0x2F, 0x6060, 0, 0xFD), 4)
    body = struct.pack("<HBHBI", 0x2000, 0x2F, 0x6060, 0, 0xFD)  # the same counter: a retry
    m.fpwr(0x1002, 0x1000, (struct.pack("<HHBB", len(body), 0, 0, 0x43) + body).ljust(128, b"\0"))
    assert not m.fprd(0x1002, 0x080D, 1)[0] & 0x08 and chain.slaves[1].coe.retries == 1
    assert struct.unpack_from("<I", refused, 6)[0] == 0x06090030  # no current mode (−3)


def _to_op(m: Master, station: int) -> None:
    _mailboxes(m, station)
    m.fpwr(station, 0x0120, struct.pack("<H", 0x12))
    # default PDOs: controlword out (2 bytes at 0x1100), statusword in (2 bytes at 0x1180)
    pd = struct.pack("<HHBBBB", 0x1100, 2, 0x64, 0, 1, 0) + struct.pack(
        "<HHBBBB", 0x1180, 2, 0x20, 0, 1, 0
    )
    assert m.fpwr(station, 0x0810, pd) == 1
    base = 0x10 * (station - 0x1001) * 4  # logical: outputs at base, inputs at base + 2
    fmmus = struct.pack("<IHBBHBBB3x", base, 2, 0, 7, 0x1100, 0, 2, 1) + struct.pack(
        "<IHBBHBBB3x", base + 2, 2, 0, 7, 0x1180, 0, 1, 1
    )
    assert m.fpwr(station, 0x0600, fmmus) == 1
    m.fpwr(station, 0x0120, struct.pack("<H", 0x04))
    m.fpwr(station, 0x0120, struct.pack("<H", 0x08))
    assert struct.unpack("<H", m.fprd(station, 0x0130, 2))[0] == 0x08


def _lrw(m: Master, address: int, data: bytes) -> tuple[bytes, int]:
    body = struct.pack("<BBIHH", LRW, 1, address, len(data), 0) + data
    payload = bytearray(struct.pack("<H", (len(body) + 2) | 0x1000) + body + b"\0\0")
    m.frame(payload)
    return bytes(payload[12 : 12 + len(data)]), struct.unpack_from("<H", payload, 12 + len(data))[0]


def test_logical_process_data_and_the_sm_watchdog(chain: EthercatCart) -> None:
    m = Master(chain)
    _addressed(m)
    _to_op(m, 0x1001)
    drive = chain.slaves[0].drive
    for cw in (0x06, 0x07, 0x0F):
        m.now_ns += MS
        data, wkc = _lrw(m, 0, struct.pack("<HH", cw, 0))
        assert wkc == 3  # one slave: outputs written (+2), inputs read (+1)
    assert drive.state.name == "OPERATION_ENABLED"
    m.now_ns += MS
    data, _ = _lrw(m, 0, struct.pack("<HH", 0x0F, 0))
    assert struct.unpack_from("<H", data, 2)[0] & 0x6F == 0x27  # statusword in the frame
    watchdog_ns = 100 * MS  # the default: 1000 × 100 µs
    assert chain.check_watchdogs(m.now_ns + watchdog_ns) == []
    assert chain.check_watchdogs(m.now_ns + watchdog_ns + 1) == [0]
    slave = chain.slaves[0]
    assert (slave.esc.al_status, slave.esc.al_status_code) == (0x14, 0x001B)
    assert drive.torque_nm == 0.0 and drive.state.name == "FAULT"
    assert slave.esc.mem[0x0440] & 0x01 == 0 and slave.esc.mem[0x0442] == 1
    assert slave.coe.outbox or slave.esc.sm_full[1]  # the EMCY 0xA000 in the mailbox


def test_malformed_frames_are_dropped_not_answered(chain: EthercatCart) -> None:
    with pytest.raises(FrameError):
        process_payload(chain.escs, bytearray(b"\x20\x10\x01"), 0)
    assert chain.process_frame(b"\xff" * 12 + b"\x08\x00" + bytes(46), 0) is None
    assert chain.dropped_frames == 1
    frame = b"\xff" * 6 + b"\x01" * 6 + b"\x88\xa4" + struct.pack("<H", 14 | 0x1000)
    frame += struct.pack("<BBHHHH", BRD, 7, 0, 0, 2, 0) + bytes(4)
    back = chain.process_frame(frame, 0)
    assert back is not None and back[6] == 0x03 and back[-2:] == b"\x02\x00"


def test_the_dictionary_has_the_real_epos3s_motor_data_and_not_cia402s_generic_objects() -> None:
    """As the epos3-ethercat profile has it from a real EPOS3's dictionary ([XDC]):
    0x2076 rated torque read-only = 0x6410:1 × 0x6410:6 / 1000 (µN·m), from the drive
    configuration's motor data at power-on; no 0x6072, 0x6076 or 0x607E (abort
    0x06020000 both ways); the simulated torque scale and limit follow the motor data."""
    from dmcd.sim import SimDriveConfig
    from dmcd.sim.ethercat.coe import SdoAbort

    motor = SimDriveConfig(rated_torque_nm=0.2, torque_constant_nm_per_a=0.025)
    c = EthercatCart(CartParams(noise_std_counts=0.0), 0.0, 0.001, motor)
    try:
        objects, drive = c.slaves[0].objects, c.slaves[0].drive

        def u32(index: int, sub: int) -> int:
            value: int = struct.unpack("<I", objects.upload(index, sub))[0]
            return value

        assert struct.unpack("<H", objects.upload(0x6410, 1))[0] == 8000  # 0.2 N·m / Kt
        assert u32(0x6410, 6) == 25_000 and u32(0x2076, 0) == 200_000
        for index in (0x6072, 0x6076, 0x607E):
            with pytest.raises(SdoAbort) as abort:
                objects.upload(index, 0)
            assert abort.value.code == 0x06020000
            with pytest.raises(SdoAbort) as abort:
                objects.download(index, 0, b"\0\0")
            assert abort.value.code == 0x06020000
        with pytest.raises(SdoAbort) as abort:
            objects.download(0x2076, 0, struct.pack("<I", 250_000))
        assert abort.value.code == 0x06010002  # read-only
        assert u32(0x2076, 0) == 200_000
        # the XDC's own motor data give its own 0x2076 (0x000192B0)
        objects.download(0x6410, 1, struct.pack("<H", 7580))
        objects.download(0x6410, 6, struct.pack("<I", 13_600))
        assert u32(0x2076, 0) == 103_088 == 0x000192B0
        assert drive.nm_per_permille == pytest.approx(0.103e-3)  # the drive's ‰, in mN·m
        # no 0x6072: the output current limit bounds the torque (20 A × 13.6 mN·m/A)
        objects.download(0x6410, 2, struct.pack("<H", 10_000))
        assert drive.max_permille == 10_000 * 13_600 // (103 * 1000)
    finally:
        c.close()
