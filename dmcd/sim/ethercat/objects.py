"""The CoE object dictionary of a simulated EPOS3 EtherCAT slave.

The EtherCAT objects live here; every other object is the CAN simulation's (the
``SimulatedEpos3``'s canopen ``LocalNode`` with its live values and write reactions):

- 0x1C00 sync manager communication types (4: mailbox out/in, outputs, inputs);
- 0x1C12 / 0x1C13 RxPDO / TxPDO assignment (UINT8 count, UINT16 entries 0x1600–0x1603 /
  0x1A00–0x1A03), and the mappings 0x1600–0x1603 / 0x1A00–0x1A03 (UINT8 count, UINT32
  ``index<<16 | sub<<8 | bits``): written in PRE-OP only (abort 0x08000022 elsewhere),
  entries while the count is 0, the count checked against the dictionary (mappable,
  size); a PDO up to the sync manager's room (``MAX_PDO_BITS``);
- 0x6502 supported drive modes 0x3E5 (PP, PV, HM, IP, CSP, CSV, CST: bits 0, 2, 5..9):
  no maxon current mode over EtherCAT; 0x6060 takes 10 (CST) only, the one torque mode
  the simulation has (others: 0x06090030);
- the motor data as the ``epos3-ethercat`` profile has them from a real EPOS3's
  dictionary ([XDC] in ``dmcd.drives.profiles``): 0x6410:1 nominal current (mA), :2
  output current limit (mA), :6 torque constant (µN·m/A), and 0x2076 rated torque
  (UNSIGNED32, µN·m, read-only: abort 0x06010002 on a write) = 0x6410:1 × 0x6410:6 /
  1000, as the XDC's own values are (7580 mA × 13600 µN·m/A / 1000 = 103088). At power-on
  the nominal current is the drive configuration's rated torque / torque constant, so
  that 0x2076 is its ``rated_torque_nm``; the simulated drive's torque scale (the CAN
  model's 0x6076, in mN·m, which the master cannot reach here) follows 0x2076, and its
  CST limit (the model's 0x6072) the output current limit 0x6410:2 × the torque constant
  (the real drive limits its torque so, having no 0x6072), at power-on and at each
  write of 0x6410:1, :2 or :6;
- no 0x6072, 0x6076 or 0x607E, as in the XDC: an upload or download aborts 0x06020000
  (object does not exist), as a real slave answers.

The process-data image of a slave is ``ProcessImage``: the assigned PDOs compiled into
one little-endian ``struct`` each way with the getters / setters of the mapped objects.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from canopen import SdoAbortedError

from dmcd.errors import ConfigError
from dmcd.sim.ethercat.coe import SdoAbort
from dmcd.sim.pdo import (
    ABORT_DEVICE_STATE,
    ABORT_VALUE_RANGE,
    MappingError,
    compile_mapping,
    find_variable,
)

SUPPORTED_MODES = 0x3E5
MODE_CST = 10
MAX_PDO_BITS = 8 * 64
RX_ASSIGN, TX_ASSIGN = 0x1C12, 0x1C13
RX_MAPS = range(0x1600, 0x1604)
TX_MAPS = range(0x1A00, 0x1A04)
MAX_ASSIGNED = 4
MAX_MAPPED = 8
ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
ABORT_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
_SM_TYPES = (1, 2, 3, 4)
ABSENT = frozenset((0x6072, 0x6076, 0x607E))  # [XDC]: max torque, rated torque, polarity
RATED_TORQUE = 0x2076  # UNSIGNED32 µN·m, read-only [XDC]
MOTOR_DATA = 0x6410
NOMINAL_CURRENT, OUTPUT_CURRENT_LIMIT, TORQUE_CONSTANT = 1, 2, 6  # 0x6410: mA, mA, µN·m/A
_SCALE = 0x6076  # the CAN model's rated torque (mN·m): the simulated drive's ‰ scale
_LIMIT = 0x6072  # the CAN model's max torque (‰): its CST limit


@dataclass(frozen=True)
class ProcessImage:
    """The compiled process data of one slave: outputs (RxPDOs) and inputs (TxPDOs)."""

    outputs: struct.Struct
    setters: tuple[Callable[[int], None], ...]
    inputs: struct.Struct
    getters: tuple[Callable[[], int], ...]


class EcatObjects:
    """The EtherCAT side of one slave's dictionary; ``pre_op`` says whether PDO
    configuration may change now (the slave's AL state is PRE-OP)."""

    def __init__(self, drive: Any, pre_op: Callable[[], bool]) -> None:
        self.drive = drive
        self.od = drive.node.object_dictionary
        self._pre_op = pre_op
        # every subindex 1..capacity, and the count (sub 0) that says how many count
        self.entries: dict[int, list[int]] = {
            RX_ASSIGN: [0x1600, 0, 0, 0], TX_ASSIGN: [0x1A00, 0, 0, 0],
        }  # fmt: skip
        self.count: dict[int, int] = {RX_ASSIGN: 1, TX_ASSIGN: 1}
        glue = drive.glue
        for index in (*RX_MAPS, *TX_MAPS):
            present = index in self.od
            self.entries[index] = [
                glue.value(index, s) if present else 0 for s in range(1, MAX_MAPPED + 1)
            ]
            self.count[index] = glue.value(index, 0) if present else 0
        cfg = drive.config
        nominal_ma = round(cfg.rated_torque_nm / cfg.torque_constant_nm_per_a * 1e3)
        if not 1 <= nominal_ma <= 0xFFFF:
            raise ConfigError(
                f"rated_torque_nm / torque_constant_nm_per_a = {nominal_ma} mA does not fit "
                "0x6410:1 nominal current (UNSIGNED16 mA, 1..65535)"
            )
        glue.store(MOTOR_DATA, NOMINAL_CURRENT, nominal_ma)
        self._follow_motor_data()

    def rated_torque_unm(self) -> int:
        """0x2076: nominal current (mA) × torque constant (µN·m/A) / 1000, in µN·m."""
        glue = self.drive.glue
        nominal_ma = int(glue.value(MOTOR_DATA, NOMINAL_CURRENT))
        return nominal_ma * int(glue.value(MOTOR_DATA, TORQUE_CONSTANT)) // 1000

    def _follow_motor_data(self) -> None:
        """The CAN model's torque path from the motor data: its ‰ scale (0x6076, mN·m)
        from 0x2076, and its CST limit (0x6072, ‰) from the output current limit
        0x6410:2 × Kt, the real drive's one torque limit (it has no 0x6072)."""
        glue = self.drive.glue
        scale_mnm = round(self.rated_torque_unm() / 1000)
        limit_ma = int(glue.value(MOTOR_DATA, OUTPUT_CURRENT_LIMIT))
        kt_unm = int(glue.value(MOTOR_DATA, TORQUE_CONSTANT))
        permille = limit_ma * kt_unm // (scale_mnm * 1000) if scale_mnm else 0
        node = self.drive.node
        node.set_data(_SCALE, 0, struct.pack("<I", scale_mnm))
        node.set_data(_LIMIT, 0, struct.pack("<H", min(permille, 0xFFFF)))

    # ------------------------------------------------------------------ SDO

    def upload(self, index: int, sub: int) -> bytes:
        """The value of ``index:sub`` (raises SdoAbort)."""
        if index == 0x1C00:
            if sub == 0:
                return bytes((len(_SM_TYPES),))
            if sub <= len(_SM_TYPES):
                return bytes((_SM_TYPES[sub - 1],))
            raise SdoAbort(ABORT_NO_SUBINDEX)
        if index in self.entries:
            if sub == 0:
                return bytes((self.count[index],))
            entries = self.entries[index]
            if sub > len(entries):
                raise SdoAbort(ABORT_NO_SUBINDEX)
            return struct.pack("<H" if index in (RX_ASSIGN, TX_ASSIGN) else "<I", entries[sub - 1])
        if index == 0x6502 and sub == 0:
            return struct.pack("<I", SUPPORTED_MODES)
        if index == RATED_TORQUE:
            if sub:
                raise SdoAbort(ABORT_NO_SUBINDEX)
            return struct.pack("<I", self.rated_torque_unm())
        if index in ABSENT:
            raise SdoAbort(ABORT_NO_OBJECT)
        try:
            return bytes(self.drive.node.get_data(index, sub, check_readable=True))
        except SdoAbortedError as exc:
            raise SdoAbort(exc.code) from exc

    def download(self, index: int, sub: int, data: bytes) -> None:
        """Write ``index:sub`` (raises SdoAbort)."""
        if index in ABSENT:
            raise SdoAbort(ABORT_NO_OBJECT)
        if index in (0x1C00, 0x6502) or (index, sub) == (RATED_TORQUE, 0):
            raise SdoAbort(ABORT_READ_ONLY)
        if index == RATED_TORQUE:
            raise SdoAbort(ABORT_NO_SUBINDEX)
        if index in self.entries:
            if not self._pre_op():
                raise SdoAbort(ABORT_DEVICE_STATE)  # PDO configuration: in PRE-OP only
            self._write_list(index, sub, data)
            return
        if index == 0x6060 and data and struct.unpack("<b", data[:1])[0] != MODE_CST:
            raise SdoAbort(ABORT_VALUE_RANGE)
        try:
            self.drive.node.set_data(index, sub, data, check_writable=True)
        except SdoAbortedError as exc:
            raise SdoAbort(exc.code) from exc
        if index == MOTOR_DATA and sub in (NOMINAL_CURRENT, OUTPUT_CURRENT_LIMIT, TORQUE_CONSTANT):
            self._follow_motor_data()  # 0x2076 or the torque limit changed

    def _write_list(self, index: int, sub: int, data: bytes) -> None:
        entries = self.entries[index]
        assign = index in (RX_ASSIGN, TX_ASSIGN)
        if sub == 0:
            n = _unsigned(data, 1)
            if n > len(entries):
                raise SdoAbort(ABORT_VALUE_RANGE)
            if assign:
                allowed = RX_MAPS if index == RX_ASSIGN else TX_MAPS
                if any(e not in allowed for e in entries[:n]):
                    raise SdoAbort(ABORT_VALUE_RANGE)
                if sum(self._bits_of(m) for m in entries[:n]) > MAX_PDO_BITS:
                    raise SdoAbort(0x06040042)  # the PDOs exceed the sync manager
            else:
                try:
                    compile_mapping(
                        self.od, entries[:n], receive=index in RX_MAPS, max_bits=MAX_PDO_BITS
                    )
                except MappingError as exc:
                    raise SdoAbort(exc.code) from exc
            self.count[index] = n
            return
        if sub > len(entries):
            raise SdoAbort(ABORT_NO_SUBINDEX)
        if self.count[index]:
            raise SdoAbort(ABORT_DEVICE_STATE)  # CiA 301: the count 0 first
        entries[sub - 1] = _unsigned(data, 2 if assign else 4)

    def _bits_of(self, mapping: int) -> int:
        return sum(w & 0xFF for w in self.entries[mapping][: self.count[mapping]])

    # ------------------------------------------------------------------ process data

    def words(self, assign: int) -> list[int]:
        """The mapping words of the PDOs assigned by ``assign`` (0x1C12 / 0x1C13), in order."""
        maps = self.entries[assign][: self.count[assign]]
        return [w for m in maps for w in self.entries[m][: self.count[m]]]

    def bits(self, assign: int) -> int:
        return sum(w & 0xFF for w in self.words(assign))

    def compile(self) -> ProcessImage:
        """The assigned PDOs compiled (raises MappingError if the dictionary refuses)."""
        rx = compile_mapping(self.od, self.words(RX_ASSIGN), receive=True, max_bits=MAX_PDO_BITS)
        tx = compile_mapping(self.od, self.words(TX_ASSIGN), receive=False, max_bits=MAX_PDO_BITS)
        return ProcessImage(
            rx.codec, tuple(self._setter(i, s) for i, s in rx.entries),
            tx.codec, tuple(self._getter(i, s) for i, s in tx.entries),
        )  # fmt: skip

    def _getter(self, index: int, sub: int) -> Callable[[], int]:
        live = self.drive.glue.live.get((index, sub))
        if live is not None:
            return live  # type: ignore[no-any-return]
        if index == 0x6502:
            return lambda: SUPPORTED_MODES
        constant = int(self.drive.glue.value(index, sub))  # a configuration object
        return lambda: constant

    def _setter(self, index: int, sub: int) -> Callable[[int], None]:
        fast = self.drive.glue.setters.get((index, sub))
        if fast is not None:
            return fast  # type: ignore[no-any-return]
        var = find_variable(self.od, index, sub)
        assert var is not None  # compile_mapping checked it
        node = self.drive.node

        def write(value: int) -> None:  # another object: as if written by SDO
            try:
                node.set_data(index, sub, var.encode_raw(value))
            except SdoAbortedError:
                self.drive.refused_rpdo_writes += 1

        return write


def _unsigned(data: bytes, size: int) -> int:
    if len(data) < size:
        raise SdoAbort(ABORT_LENGTH)
    return int.from_bytes(data[:size], "little")
