"""The EtherCAT backend (dmcd.drives.ethercat_backend).

Unit tests against fake slaves and a fake master (the set-up's CoE sequence, the
identity check, the AL code table, the codecs, the working-counter check), and one
test against the simulated slaves (``dmcd sim-drives --bus ethercat``) with the master
in a private network namespace on a veth pair (tests/ethercat_master_probe.py).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from dmcd.drives import cia402
from dmcd.drives.epos3 import DriveSetupError
from dmcd.drives.ethercat_backend import (
    AL_STATUS_CODES,
    OP,
    SAFE_OP,
    STATE_ERROR,
    EcatSetup,
    EthercatBus,
    EthercatDrives,
    al_status_text,
    check_chain,
    configure_slave,
    state_text,
    watchdog_ticks,
)
from dmcd.drives.profiles import VENDOR_MAXON
from dmcd.drives.units import Units
from tests.ethercat_netns import VethNs, veth  # noqa: F401 - the fixture

ROOT = Path(__file__).resolve().parents[1]
PRODUCT_EPOS3_ETHERCAT = 0x64400000  # [XDC], as epos3-ethercat's identity has it


class FakeSdoError(Exception):
    """pysoem.SdoError as the backend reads it: the abort code."""

    def __init__(self, abort_code: int) -> None:
        super().__init__(f"SDO abort 0x{abort_code:08X}")
        self.abort_code = abort_code


class FakeSlave:
    """A slave's CoE dictionary as a dict (an EPOS3 70/10 EtherCAT's objects, [XDC]: no
    0x6072, 0x6076, 0x607E); every sdo_write recorded in order."""

    def __init__(self, man: int = VENDOR_MAXON, product: int = PRODUCT_EPOS3_ETHERCAT) -> None:
        self.man, self.id, self.name = man, product, "EPOS3"
        self.state, self.al_status = OP, 0
        self.output = b""
        self.inputs = struct.pack("<Hih", 0x0250, 0, 0)
        self.od: dict[tuple[int, int], bytes] = {
            (0x1018, 1): struct.pack("<I", man), (0x1018, 2): struct.pack("<I", product),
            (0x1000, 0): struct.pack("<I", 0x00020192),
            (0x2076, 0): struct.pack("<I", 250_000),  # rated torque µN·m: 0.25 N·m
            (0x6410, 2): struct.pack("<H", 10_000),
        }  # fmt: skip
        self.absent = {0x6072, 0x6076, 0x607E}
        self.read_only = {(0x2076, 0), (0x1018, 1), (0x1018, 2), (0x1000, 0)}
        self.writes: list[tuple[int, int, bytes]] = []
        self.reads: list[tuple[int, int]] = []
        self.ignore: set[tuple[int, int]] = set()  # acknowledged, not applied

    @property
    def input(self) -> bytes:
        return self.inputs

    def sdo_read(self, index: int, subindex: int, size: int = 0) -> bytes:
        self.reads.append((index, subindex))
        if index in self.absent:
            raise FakeSdoError(0x06020000)
        if (index, subindex) == (0x6061, 0):
            return self.od.get((0x6060, 0), b"\x00")
        return self.od[(index, subindex)]

    def sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        self.writes.append((index, subindex, data))
        if index in self.absent:
            raise FakeSdoError(0x06020000)
        if (index, subindex) in self.read_only:
            raise FakeSdoError(0x06010002)
        if (index, subindex) not in self.ignore:
            self.od[(index, subindex)] = data

    def mbx_receive(self) -> int:
        return 0

    def write_state(self) -> int:
        return 1


SETUP = EcatSetup(position=1, abort_connection="quick_stop", rated_torque_mnm=250,
                  max_torque_permille=2000, period_us=1000, rated_torque_nm=0.25,
                  current_limit_ma=20_000)  # fmt: skip


def test_setup_maps_the_pdos_with_the_standard_sequence_and_cst() -> None:
    slave = FakeSlave()
    configure_slave(slave, SETUP)
    w = [(i, s) for i, s, _ in slave.writes]
    # assignment cleared, mapping cleared, entries, mapping count, assigned, assignment count
    rx = [(0x1C12, 0), (0x1600, 0), (0x1600, 1), (0x1600, 2), (0x1600, 0), (0x1C12, 1),
          (0x1C12, 0)]  # fmt: skip
    tx = [(0x1C13, 0), (0x1A00, 0), (0x1A00, 1), (0x1A00, 2), (0x1A00, 3), (0x1A00, 0),
          (0x1C13, 1), (0x1C13, 0)]  # fmt: skip
    start = w.index((0x1C12, 0))
    assert w[start : start + len(rx)] == rx
    start = w.index((0x1C13, 0))
    assert w[start : start + len(tx)] == tx
    od = slave.od
    assert struct.unpack("<I", od[(0x1600, 2)])[0] == 0x60710010  # target torque
    assert struct.unpack("<I", od[(0x1A00, 2)])[0] == 0x60640020  # position actual
    assert struct.unpack("<I", od[(0x1A00, 3)])[0] == 0x60770010  # torque actual
    assert od[(0x1C12, 0)] == b"\x01" and struct.unpack("<H", od[(0x1C12, 1)])[0] == 0x1600
    assert od[(0x6060, 0)] == struct.pack("<b", 10)
    assert (od[(0x60C2, 1)], od[(0x60C2, 2)]) == (b"\x01", struct.pack("<b", -3))
    # the power stage goes off before anything else is written
    assert slave.writes[0] == (0x6040, 0, b"\x00\x00")


def test_setup_follows_the_epos3_ethercat_profile() -> None:
    """The profile's objects, not CiA 402's generic ones: the identity read from 0x1018
    and 0x1000 first, the rated torque 0x2076 read (never written), no 0x6072, 0x6076 or
    0x607E touched, the output current limit 0x6410:2 written as the drive's own limit."""
    slave = FakeSlave()
    configure_slave(slave, SETUP)
    assert slave.reads[:3] == [(0x1018, 1), (0x1018, 2), (0x1000, 0)]
    assert (0x2076, 0) in slave.reads
    written = {(i, s) for i, s, _ in slave.writes}
    assert not {i for i, _ in written} & {0x6072, 0x6076, 0x607E, 0x2076}
    assert struct.unpack("<H", slave.od[(0x6410, 2)])[0] == 20_000
    assert (0x6007, 0) in written  # abort connection, where the slave has it


def test_a_write_the_slave_does_not_keep_is_refused_at_read_back() -> None:
    slave = FakeSlave()
    slave.ignore.add((0x6410, 2))
    with pytest.raises(DriveSetupError) as err:
        configure_slave(slave, SETUP)
    assert str(err.value) == "EtherCAT slave 1: read-back: 0x6410:2: wrote 20000, read 10000"


def test_a_wrong_rated_torque_is_refused_naming_both_values_and_the_object() -> None:
    slave = FakeSlave()
    slave.od[(0x2076, 0)] = struct.pack("<I", 200_000)  # the motor data say 0.2 N·m
    with pytest.raises(DriveSetupError) as err:
        configure_slave(slave, SETUP)
    assert str(err.value).startswith(
        "EtherCAT slave 1: rated torque 0x2076:0 reads 200000 µN·m = 0.2 N·m (drives.profile "
        "epos3-ethercat), drives.rated_torque_nm is 0.25 N·m"
    )
    slave.od[(0x2076, 0)] = struct.pack("<I", 250)  # 0.25 N·m if it were mN·m
    with pytest.raises(DriveSetupError, match="read as mN·m it would match"):
        configure_slave(slave, SETUP)
    slave.od[(0x2076, 0)] = struct.pack("<I", 252_400)  # within 1 %: accepted
    configure_slave(slave, SETUP)


def test_a_wrong_identity_in_the_dictionary_is_refused_naming_both() -> None:
    slave = FakeSlave()
    slave.od[(0x1018, 2)] = struct.pack("<I", 0x69500000)  # an EPOS4 Micro EtherCAT
    with pytest.raises(DriveSetupError) as err:
        configure_slave(slave, SETUP)
    assert str(err.value) == (
        "EtherCAT slave 1: identity check: vendor id 0x000000FB, product code 0x69500000 "
        "found; expected vendor id 0x000000FB, product code 0x64400000 (drives.profile "
        "epos3-ethercat: maxon EPOS3 70/10 EtherCAT (CoE), the seed's cart)"
    )
    assert not slave.writes  # refused before anything is written
    pinned = replace(SETUP, product_code=0x64400001)  # drives.product_code pins it
    with pytest.raises(DriveSetupError, match="expected vendor id 0x000000FB, product code "
                       "0x64400001"):  # fmt: skip
        configure_slave(FakeSlave(), pinned)


def test_reversed_polarity_and_a_can_profile_are_refused() -> None:
    with pytest.raises(DriveSetupError, match=r"polarity: drives.profile epos3-ethercat has "
                       r"no 0x607E"):  # fmt: skip
        configure_slave(FakeSlave(), replace(SETUP, polarity=0xC0))
    with pytest.raises(DriveSetupError, match="epos3-can is a can drive, not an EtherCAT one"):
        configure_slave(FakeSlave(), replace(SETUP, profile="epos3-can"))


def test_identity_mismatch_is_refused_naming_both() -> None:
    setups = {1: SETUP, 2: replace(SETUP, position=2)}
    with pytest.raises(DriveSetupError) as err:
        check_chain([FakeSlave(), FakeSlave(0x2, 0x044C2C52)], setups)
    assert str(err.value) == (
        "EtherCAT slave 2 ('EPOS3', SII): identity check: vendor id 0x00000002, product code "
        "0x044C2C52 found; expected vendor id 0x000000FB, product code 0x64400000 "
        "(drives.profile epos3-ethercat: maxon EPOS3 70/10 EtherCAT (CoE), the seed's cart)"
    )
    with pytest.raises(DriveSetupError, match="1 slave"):
        check_chain([FakeSlave()], setups)
    check_chain([FakeSlave(), FakeSlave()], setups)  # the right chain passes
    check_chain([FakeSlave(0x2, 0x044C2C52), FakeSlave()], {2: setups[2]})  # 1 is not ours


def test_al_codes_and_states_in_words() -> None:
    for code in (0x0011, 0x0017, 0x001A, 0x001B, 0x001D, 0x001E, 0x002C):
        assert code in AL_STATUS_CODES
    assert al_status_text(0x001B).startswith("0x001B sync manager watchdog")
    assert "unknown" in al_status_text(0x7777)
    assert state_text(SAFE_OP | STATE_ERROR) == "SAFE-OP + ERROR"
    assert state_text(OP) == "OP"


def test_watchdog_ticks_at_the_default_divider() -> None:
    assert watchdog_ticks(100.0, 2498) == 1000  # 100 µs ticks
    with pytest.raises(DriveSetupError, match=r"0x0420 takes 1\.\.65535"):
        watchdog_ticks(10_000.0, 2498)


class FakeMaster:
    def __init__(self, slaves: list[FakeSlave]) -> None:
        self.slaves = slaves
        self.state = OP
        self.expected_wkc = 3 * len(slaves)
        self.wkc = self.expected_wkc
        self.sent: list[list[bytes]] = []

    def send_processdata(self) -> int:
        self.sent.append([s.output for s in self.slaves])
        return 1

    def receive_processdata(self, timeout: int = 2000) -> int:
        return self.wkc

    def read_state(self) -> int:
        return min(s.state for s in self.slaves)

    def write_state(self) -> int:
        return 1

    def state_check(self, expected_state: int, timeout: int = 50000) -> int:
        return expected_state

    def close(self) -> None:
        pass


def _pair() -> tuple[FakeMaster, EthercatBus, EthercatDrives]:
    slaves = [FakeSlave(), FakeSlave()]
    master = FakeMaster(slaves)
    bus = EthercatBus(master, 0.001, 4e-4, "ethercat fake0")
    units = Units(metres_per_count=1e-6, rated_torque_nm=0.25, torque_constant_nm_per_a=0.025)
    return master, bus, EthercatDrives(bus, (1, 2), units)


def test_cycle_decodes_inputs_and_a_torque_acts_from_the_next_frame() -> None:
    master, _bus, pair = _pair()
    for s, counts in zip(master.slaves, (1234, -5), strict=True):
        s.inputs = struct.pack("<Hih", 0x1237, counts, 40)  # Operation enabled, following
    pair.enable()
    fb = pair.sync(0.0)
    assert fb.ok and (fb.counts_a, fb.counts_b) == (1234, -5)
    assert pair.enabled
    pair.command(0.1, -0.05)  # 400 ‰ and -200 ‰ of 0.25 N·m
    assert master.sent[-1] == [b"", b""]  # nothing sent by command itself
    pair.sync(0.001)
    assert master.sent[-1] == [struct.pack("<Hh", cia402.CW_ENABLE_OPERATION, 400),
                               struct.pack("<Hh", cia402.CW_ENABLE_OPERATION, -200)]  # fmt: skip


def test_wrong_working_counter_is_missing_feedback_then_a_fault_between_cycles() -> None:
    master, bus, pair = _pair()
    for s in master.slaves:
        s.inputs = struct.pack("<Hih", 0x1237, 7, 0)
    pair.enable()
    assert pair.sync(0.0).ok
    master.wkc = 2  # slave 2 fell out of OP
    master.slaves[1].state, master.slaves[1].al_status = SAFE_OP | STATE_ERROR, 0x001B
    fb = pair.sync(0.001)
    assert not fb.ok and bus.anomalies["wrong_wkc"] == 1
    assert pair.fault is None  # nothing read in the cycle
    grown = bus.report()  # between cycles: the AL states are read
    assert grown == {"wrong_wkc": 1}
    assert pair.fault is not None and pair.fault_kind == "bus"
    assert "slave 2: SAFE-OP + ERROR" in pair.fault and "0x001B" in pair.fault
    assert not pair.enable()  # refused while latched


def _netns_master(v: VethNs, *args: str) -> dict[str, Any]:
    argv = v.ns.command([sys.executable, str(ROOT / "tests" / "ethercat_master_probe.py"),
                         v.master_if, v.slaves_if, *args])  # fmt: skip
    # this checkout's dmcd, in the probe and the slaves it starts (not an installed one)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def test_against_the_simulated_slaves(veth: VethNs) -> None:  # noqa: F811 - the fixture
    out = _netns_master(veth)
    assert out["enabled"] is True
    assert out["cycles"] == 300 and out["not_ok"] == 0 and out["wrong_wkc"] == 0
    assert out["moved_counts"] > 0  # a positive torque moved the cart
    # slaves gone: every frame is missing feedback, and the next report latches a fault
    assert out["after_kill"]["not_ok"] == out["after_kill"]["cycles"]
    assert out["after_kill"]["wrong_wkc"] == out["after_kill"]["cycles"]


def test_against_the_simulated_slaves_a_wrong_identity_or_rated_torque_is_refused(
    veth: VethNs,  # noqa: F811 - the fixture
) -> None:
    """SOEM's real set-up against the simulated slaves (their motor data: 0.2 N·m): the
    SII identity against drives.product_code pinned to another product, then the
    slaves' own rated torque 0x2076 against drives.rated_torque_nm 0.25 N·m."""
    out = _netns_master(veth, "--refusals")
    assert out["identity"] == (
        "EtherCAT slave 1 ('EPOS3 70/10', SII): identity check: vendor id 0x000000FB, "
        "product code 0x64400000 found; expected vendor id 0x000000FB, product code "
        "0x64400001 (drives.profile epos3-ethercat: maxon EPOS3 70/10 EtherCAT (CoE), the "
        "seed's cart)"
    )
    assert out["rated_torque"].startswith(
        "EtherCAT slave 1: rated torque 0x2076:0 reads 200000 µN·m = 0.2 N·m (drives.profile "
        "epos3-ethercat), drives.rated_torque_nm is 0.25 N·m"
    )


def test_no_answer_or_a_stale_al_state_is_a_bus_fault_not_a_new_set_up() -> None:
    master, bus, pair = _pair()
    for s in master.slaves:
        s.inputs = struct.pack("<Hih", 0x1237, 7, 0)
    pair.enable()
    assert pair.sync(0.0).ok
    master.wkc = 0  # the link stalled: SOEM's AL status read came back empty (zeros)
    master.slaves[0].state = 0
    master.slaves[1].state = 0x3C  # no AL state: a stale reply matched by its index
    assert not pair.sync(0.001).ok
    bus.report()
    assert bus.anomalies["implausible_al_state"] == 3  # read three times, then given up
    assert pair.fault is not None and pair.fault_kind == "bus"
    assert "slave 1: no answer to the AL status read" in pair.fault
    assert not pair.needs_setup  # nothing said the slave lost its configuration
