"""PDO codecs of the simulated drive: a mapping is compiled once into a ``struct.Struct``.

A PDO mapping (0x1600+/0x1A00+) is a list of words ``index<<16 | subindex<<8 | bits``.
It is checked against the object dictionary when the master sets sub0 = n (as CiA 301
asks) and compiled then, so that the SYNC path only packs and unpacks plain ints.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from canopen.objectdictionary import ODVariable
from canopen.objectdictionary import datatypes as dt

PDO_NOT_VALID = 1 << 31
"""COB-ID bit 31: the PDO does not exist (is disabled)."""
PDO_EXTENDED = 1 << 29
"""COB-ID bit 29: a 29-bit identifier (not supported by the simulated drive)."""
MAX_PDO_BITS = 64
"""Classic CAN: at most 8 data bytes per PDO."""
MAX_MAPPED_OBJECTS = 8

ABORT_CANNOT_MAP = 0x06040041  # object cannot be mapped to the PDO
ABORT_PDO_TOO_LONG = 0x06040042  # number and length of mapped objects exceed the PDO
ABORT_VALUE_RANGE = 0x06090030  # value range of parameter exceeded
ABORT_DEVICE_STATE = 0x08000022  # data cannot be transferred because of the device state

_FORMATS: dict[int, str] = {
    dt.BOOLEAN: "?",
    dt.INTEGER8: "b",
    dt.UNSIGNED8: "B",
    dt.INTEGER16: "h",
    dt.UNSIGNED16: "H",
    dt.INTEGER32: "i",
    dt.UNSIGNED32: "I",
    dt.INTEGER64: "q",
    dt.UNSIGNED64: "Q",
}


class MappingError(Exception):
    """A mapping the drive refuses; ``code`` is the SDO abort code a real drive answers."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def find_variable(od: Any, index: int, subindex: int) -> Any | None:
    """The ODVariable at ``index:subindex`` of a canopen ObjectDictionary, or None."""
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, ODVariable):
        return obj if subindex == 0 else None
    if subindex not in obj:
        return None
    return obj[subindex]


@dataclass(frozen=True, slots=True)
class Mapping:
    """A compiled PDO mapping: the mapped objects in order and their little-endian codec."""

    entries: tuple[tuple[int, int], ...]
    codec: struct.Struct

    @property
    def size(self) -> int:
        """Data bytes of the PDO (the DLC a frame of it must have)."""
        return self.codec.size


def compile_mapping(
    od: Any, words: Sequence[int], *, receive: bool, max_bits: int = MAX_PDO_BITS
) -> Mapping:
    """Check ``words`` against ``od`` and compile them; raises MappingError (abort code).

    ``receive`` selects the rule for the mapped objects: an RPDO may map only writable
    objects, a TPDO only readable ones; both only integer objects whose size is the
    mapped length (bits), and the EDS must mark the object PDO-mappable.
    """
    if len(words) > MAX_MAPPED_OBJECTS:
        raise MappingError(ABORT_VALUE_RANGE, f"{len(words)} objects mapped, at most 8")
    fmt = ["<"]
    entries: list[tuple[int, int]] = []
    bits = 0
    for word in words:
        index, subindex, length = word >> 16, (word >> 8) & 0xFF, word & 0xFF
        where = f"0x{index:04X}:{subindex:02X}"
        var = find_variable(od, index, subindex)
        if var is None:
            raise MappingError(ABORT_CANNOT_MAP, f"{where} does not exist")
        char = _FORMATS.get(var.data_type)
        if char is None or length != len(var):
            raise MappingError(ABORT_CANNOT_MAP, f"{where} cannot be mapped with {length} bits")
        if not var.pdo_mappable or not (var.writable if receive else var.readable):
            raise MappingError(ABORT_CANNOT_MAP, f"{where} is not mappable to this PDO")
        fmt.append(char)
        entries.append((index, subindex))
        bits += length
    if bits > max_bits:  # CAN: 8 bytes; an EtherCAT PDO is bounded by its sync manager
        raise MappingError(ABORT_PDO_TOO_LONG, f"{bits} bits mapped, at most {max_bits}")
    return Mapping(tuple(entries), struct.Struct("".join(fmt)))


def cob_of(cob_value: int) -> int | None:
    """The 11-bit COB-ID of a PDO/EMCY/SYNC COB-ID object, or None when it is not valid.

    Bit 31 (not valid) and bit 29 (29-bit frame, not supported here) both disable it;
    bit 30 (RTR not allowed / SYNC producer) does not matter to a consumer.
    """
    if cob_value & (PDO_NOT_VALID | PDO_EXTENDED):
        return None
    return cob_value & 0x7FF


@dataclass(slots=True, eq=False)
class TxPdo:
    """One valid synchronous TPDO: its codec, the live value getters and SYNC divider;
    ``read()`` packs the getters' values (called in order), as ``codec.pack(*values)``."""

    cob_id: int
    codec: struct.Struct
    getters: tuple[Callable[[], int], ...]
    every: int  # 1..240: sent every n-th SYNC; 0: acyclic, sent on SYNC when it changed
    count: int = 0
    last: bytes = b""
    read: Callable[[], bytes] = field(init=False)

    def __post_init__(self) -> None:
        self.read = _reader(self.codec, self.getters)


@dataclass(slots=True, eq=False)
class RxPdo:
    """One valid RPDO: its codec, the setters of the mapped objects, and its pending data;
    ``apply(data)`` unpacks it and calls each setter with its value, in order."""

    cob_id: int
    codec: struct.Struct
    setters: tuple[Callable[[int], None], ...]
    synchronous: bool  # type 0..240: applied at the next SYNC; 254/255: at once
    pending: bytes | None = field(default=None)
    apply: Callable[[bytes | bytearray], None] = field(init=False)

    def __post_init__(self) -> None:
        self.apply = _applier(self.codec, self.setters)


# The SYNC path packs and unpacks every PDO every cycle: one closure per mapping length
# (the usual one to four objects) instead of a list and a zip per frame.


def _reader(codec: struct.Struct, getters: tuple[Callable[[], int], ...]) -> Callable[[], bytes]:
    pack = codec.pack
    if len(getters) == 1:
        (g0,) = getters
        return lambda: pack(g0())
    if len(getters) == 2:
        g0, g1 = getters
        return lambda: pack(g0(), g1())
    if len(getters) == 3:
        g0, g1, g2 = getters
        return lambda: pack(g0(), g1(), g2())
    if len(getters) == 4:
        g0, g1, g2, g3 = getters
        return lambda: pack(g0(), g1(), g2(), g3())
    return lambda: pack(*[get() for get in getters])


def _applier(
    codec: struct.Struct, setters: tuple[Callable[[int], None], ...]
) -> Callable[[bytes | bytearray], None]:
    unpack = codec.unpack
    if len(setters) == 1:
        (s0,) = setters

        def apply1(data: bytes | bytearray) -> None:
            (v0,) = unpack(data)
            s0(v0)

        return apply1
    if len(setters) == 2:
        s0, s1 = setters

        def apply2(data: bytes | bytearray) -> None:
            v0, v1 = unpack(data)
            s0(v0)
            s1(v1)

        return apply2
    if len(setters) == 3:
        s0, s1, s2 = setters

        def apply3(data: bytes | bytearray) -> None:
            v0, v1, v2 = unpack(data)
            s0(v0)
            s1(v1)
            s2(v2)

        return apply3

    def apply(data: bytes | bytearray) -> None:
        for setter, value in zip(setters, unpack(data), strict=True):
            setter(value)

    return apply
