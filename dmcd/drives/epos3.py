"""The master's side of one EPOS3: set-up over SDO before the cycle, PDO codecs in it.

Set-up (``configure``) runs once, each step with a timeout and an error that names the
node and the step, as the drive's profile (``dmcd.drives.profiles``, ``drives.profile``)
says: NMT pre-operational → identity (0x1018:1 vendor id and 0x1018:2 product code
against the profile's, 0x1000 device type CiA 402; a mismatch names the node and both,
expected and found, in hex) → power stage off (controlword
0x0000 "disable voltage", so that a drive found enabled, e.g. after an NMT reset
communication, drops its torque and accepts the mode) → every PDO disabled → TPDO1
(statusword, position actual, torque or current actual) on every SYNC → RPDO1
(controlword, target torque or current) synchronous → the cycle's period (0x1006
communication cycle period in µs, 0x60C2 interpolation time period as value × 10^index
s) → drive-side protection (heartbeat consumer 0x1016:1 watching the master, producer
heartbeat 0x1017, abort-connection option 0x6007) → polarity 0x607E (where the profile
has it) → mode (CST 10 or maxon current −3, those of the profile) → rated torque (written,
or the drive's own read and compared with the configuration) and torque limits →
read-back → NMT operational. CiA 402 enabling then
happens in the cycle, through the RPDO's controlword (``dmcd.drives.canopen_backend``).

The read-back reads every object the set-up wrote (its last value) over SDO, and the
mode display 0x6061: a drive that acknowledges a write without applying it (a firmware
that clamps or ignores it, a stored value that wins) is caught before the cycle starts,
above all for the protection objects, whose loss would only show the day the master
dies. A mismatch raises ``DriveSetupError`` naming the node, the object (index:sub and
its EDS name), the value written and the value read.

The SDO access (``ObjectAccess``), the identity and rated-torque checks and the
profile's polarity, mode and torque steps (``configure_torque``) are shared with the
EtherCAT set-up over CoE (``dmcd.drives.ethercat_backend.configure_slave``).

In the cycle only the precompiled ``struct`` codecs below touch the frames.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import canopen

from dmcd.drives.profiles import (
    DEFAULT_PROFILE,
    RATED_TORQUE_TOLERANCE,
    DriveProfile,
    Identity,
    ModeSpec,
    profile,
)
from dmcd.errors import ConfigError, DmcdError

COB_SYNC = 0x080
COB_EMCY = 0x080  # + node
COB_TPDO1 = 0x180  # + node
COB_RPDO1 = 0x200  # + node
COB_HEARTBEAT = 0x700  # + node
PDO_DISABLED = 0x80000000

TPDO1 = struct.Struct("<Hih")
"""statusword u16, position actual i32 (counts), torque actual ‰ or current actual mA i16."""
RPDO1 = struct.Struct("<Hh")
"""controlword u16, target torque ‰ (0x6071) or current mode setting value mA (0x2030)."""
EMCY = struct.Struct("<HB5s")
"""error code u16, error register u8, five vendor bytes."""

ABORT_OPTION = {"fault": 1, "disable_voltage": 2, "quick_stop": 3}


class DriveSetupError(DmcdError):
    """A drive could not be configured; the message names the node and the step."""


@dataclass(frozen=True)
class Epos3Setup:
    """What one drive is set up with (from the ``drives`` configuration section)."""

    node_id: int
    mode: Literal["cst", "current"]
    master_node_id: int
    heartbeat_timeout_ms: int
    drive_heartbeat_ms: int
    abort_connection: Literal["fault", "disable_voltage", "quick_stop"]
    rated_torque_mnm: int
    max_torque_permille: int
    current_limit_ma: int
    sdo_timeout_s: float
    period_us: int = 1000  # the SYNC period: 0x1006 and 0x60C2
    polarity: int = 0  # 0x607E: 0 normal, POLARITY_REVERSED for a mirror-mounted motor
    profile: str = DEFAULT_PROFILE  # dmcd.drives.profiles: what differs between drives
    rated_torque_nm: float = 0.0  # 0: rated_torque_mnm / 1000 (a drive's own is compared)
    product_code: int | None = None  # pins 0x1018:2 exactly (drives.product_code)


ABORT_NO_OBJECT = 0x06020000  # SDO abort: the object does not exist in the dictionary
POLARITY_REVERSED = 0xC0
"""0x607E bits 7 (position) and 6 (velocity) (CiA 402: 1 = multiply by −1; verified on
Synapticon's published 0x607E). CiA 402 has no torque bit: both are written, and whether
the drive reverses its torque with them in CST is to be verified on the EPOS (maxon's
firmware specification); the read-back proves only that the value was kept."""


def interpolation_period(period_us: int) -> tuple[int, int]:
    """0x60C2 (sub1 value UNSIGNED8, sub2 index INTEGER8, period = value × 10^index s)
    for a period in µs: the largest index in −6..−3 that keeps the value an integer in
    1..255, e.g. 1000 µs → (1, −3), 2500 µs → (25, −4). ``ValueError`` if none does."""
    for index in (-3, -4, -5, -6):
        scale = 10 ** (6 + index)  # µs per unit of the value
        if period_us % scale == 0 and 1 <= period_us // scale <= 255:
            return period_us // scale, index
    raise ValueError(f"{period_us} µs is not value × 10^index s with value in 1..255")


class ObjectAccess:
    """SDO access to one drive's dictionary (CANopen SDO or CoE over EtherCAT), every
    failure a ``DriveSetupError`` naming the drive (``who``, "node 1" or "EtherCAT slave
    1") and the step. ``written`` keeps the last value written to each object (in the
    order of the first write), for ``read_back``. A transport gives ``_upload`` /
    ``_download``, the exceptions it raises (``failures``) and an abort's code."""

    failures: tuple[type[BaseException], ...] = (Exception,)

    def __init__(self, who: str) -> None:
        self.who = who
        self.step = ""
        self.written: dict[tuple[int, int], tuple[str, int]] = {}
        self._errors: tuple[type[BaseException], ...] = (*self.failures, struct.error)

    def _upload(self, index: int, sub: int, size: int) -> bytes:
        raise NotImplementedError

    def _download(self, index: int, sub: int, data: bytes) -> None:
        raise NotImplementedError

    def _abort_code(self, exc: BaseException) -> int | None:
        """The SDO abort code of ``exc``, None if it is no abort."""
        return None

    def name_of(self, index: int, sub: int) -> str:
        """The object's name, as read-back errors give it ("" where none is known)."""
        return ""

    def _fail(self, what: str, exc: BaseException) -> DriveSetupError:
        return DriveSetupError(f"{self.who}: {self.step}: {what}: {exc.__class__.__name__}: {exc}")

    def read(self, index: int, sub: int, fmt: str) -> int:
        try:
            data = self._upload(index, sub, struct.calcsize(fmt))
            value: int = struct.unpack_from(fmt, data)[0]
        except self._errors as exc:
            raise self._fail(f"reading 0x{index:04X}:{sub}", exc) from exc
        return value

    def write(self, index: int, sub: int, fmt: str, value: int) -> None:
        try:
            self._download(index, sub, struct.pack(fmt, value))
        except self._errors as exc:
            raise self._fail(f"writing 0x{index:04X}:{sub} = {value}", exc) from exc
        self.written[(index, sub)] = (fmt, value)

    def write_unless_absent(self, index: int, sub: int, fmt: str, value: int) -> bool:
        """``write``, but False (nothing written, nothing to read back) when the drive
        has no such object (SDO abort 0x06020000)."""
        try:
            self.write(index, sub, fmt, value)
        except DriveSetupError as exc:
            cause = exc.__cause__
            if cause is not None and self._abort_code(cause) == ABORT_NO_OBJECT:
                return False
            raise
        return True

    def read_back(self, extra: Sequence[tuple[int, int, str, int, str]] = ()) -> None:
        """Read every object written (its last value) and the ``extra`` checks back; one
        ``DriveSetupError`` lists every mismatch (drive, index:sub, name, wrote, read)."""
        checks = [(i, s, f, v, "") for (i, s), (f, v) in self.written.items()]
        checks.extend(extra)
        wrong = []
        for index, sub, fmt, want, note in checks:
            got = self.read(index, sub, fmt)
            if got != want:
                name = self.name_of(index, sub)
                label = f"0x{index:04X}:{sub}" + (f" {name}" if name else "")
                wrong.append(f"{label}: wrote {show_value(index, fmt, want)}{note}, "
                             f"read {show_value(index, fmt, got)}")  # fmt: skip
        if wrong:
            many = f" {len(wrong)} objects differ:" if len(wrong) > 1 else ""
            raise DriveSetupError(f"{self.who}: read-back:{many} " + "; ".join(wrong))


class _Sdo(ObjectAccess):
    """CANopen SDO access to one node (python-canopen's client)."""

    failures = (canopen.SdoAbortedError, canopen.SdoCommunicationError)

    def __init__(self, node: canopen.RemoteNode, od: canopen.ObjectDictionary) -> None:
        super().__init__(f"node {node.id}")
        self.node = node
        self.od = od

    def _upload(self, index: int, sub: int, size: int) -> bytes:
        return bytes(self.node.sdo.upload(index, sub))

    def _download(self, index: int, sub: int, data: bytes) -> None:
        self.node.sdo.download(index, sub, data)

    def _abort_code(self, exc: BaseException) -> int | None:
        return exc.code if isinstance(exc, canopen.SdoAbortedError) else None

    def name_of(self, index: int, sub: int) -> str:
        return object_name(self.od, index, sub)


def object_name(od: canopen.ObjectDictionary, index: int, sub: int) -> str:
    """The EDS name of ``index:sub`` ("Consumer heartbeat time 1", "Transmit PDO 1
    mapping, Mapped object 2"); ``"?"`` when the dictionary does not have it."""
    if index not in od:
        return "?"
    obj: Any = od[index]
    if isinstance(obj, canopen.objectdictionary.ODVariable):
        return str(obj.name)
    if sub not in obj:
        return f"{obj.name}, sub {sub}"
    name = str(obj[sub].name)
    return name if name.startswith(obj.name) else f"{obj.name}, {name}"


def show_value(index: int, fmt: str, value: int) -> str:
    """A value as the read-back reports it: unsigned 32-bit ones in hex, a heartbeat
    consumer entry decoded (producer node, timeout), the others in decimal."""
    if fmt != "<I":
        return str(value)
    text = f"0x{value:08X}"
    if index == 0x1016:
        text += f" (node {(value >> 16) & 0xFF}, {value & 0xFFFF} ms)"
    return text


def _map_pdo(
    sdo: ObjectAccess, comm: int, mapping: int, cob_id: int, entries: tuple[int, ...]
) -> None:
    """Invalidate → sub0 = 0 → entries → sub0 = n → synchronous on every SYNC → valid."""
    sdo.write(comm, 1, "<I", cob_id | PDO_DISABLED)
    sdo.write(mapping, 0, "<B", 0)
    for i, entry in enumerate(entries, start=1):
        sdo.write(mapping, i, "<I", entry)
    sdo.write(mapping, 0, "<B", len(entries))
    sdo.write(comm, 2, "<B", 1)
    sdo.write(comm, 1, "<I", cob_id)


class TorqueSetup(Protocol):
    """What ``configure_torque`` reads of a drive's set-up (``Epos3Setup`` on CAN,
    ``dmcd.drives.ethercat_backend.EcatSetup`` over CoE)."""

    @property
    def polarity(self) -> int: ...
    @property
    def rated_torque_mnm(self) -> int: ...
    @property
    def rated_torque_nm(self) -> float: ...
    @property
    def max_torque_permille(self) -> int: ...
    @property
    def current_limit_ma(self) -> int: ...


def mode_spec(prof: DriveProfile, mode: str, who: str) -> ModeSpec:
    """The profile's mode ``mode``; ``DriveSetupError`` naming the drive and the allowed."""
    try:
        return prof.mode(mode)
    except ConfigError as exc:
        raise DriveSetupError(f"{who}: {exc}") from exc


def configure(
    network: canopen.Network,
    od: canopen.ObjectDictionary,
    setup: Epos3Setup,
    progress: Callable[[str], None] | None = None,
) -> canopen.RemoteNode:
    """Configure one drive over SDO (blocking; before the cycle). Returns its RemoteNode.

    Every object written is read back before NMT operational (see the module docstring);
    the protection objects are 0x1016:1 = master node id << 16 | heartbeat timeout ms,
    0x1017 = the drive's heartbeat period (ms) and 0x6007 = the abort-connection option.
    Nothing is stored (0x1010): after a power cycle, NMT reset node or reset
    communication the drive is back on its power-on values and must be set up again.
    """
    node = canopen.RemoteNode(setup.node_id, od)
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = setup.sdo_timeout_s
    sdo = _Sdo(node, od)
    nid = setup.node_id

    def step(name: str) -> None:
        sdo.step = name
        if progress is not None:
            progress(f"node {nid}: {name}")

    step("NMT pre-operational")
    node.nmt.state = "PRE-OPERATIONAL"
    step("identity check")
    prof = profile(setup.profile)
    check_identity(sdo, prof, setup.product_code)
    step("power stage off (controlword: disable voltage)")
    sdo.write(0x6040, 0, "<H", 0x0000)
    step("disable every PDO")
    for comm in (0x1400, 0x1401, 0x1402, 0x1403, 0x1800, 0x1801, 0x1802, 0x1803):
        cob = sdo.read(comm, 1, "<I")
        sdo.write(comm, 1, "<I", cob | PDO_DISABLED)
    step("TPDO1: statusword, position actual, torque/current actual on every SYNC")
    spec = mode_spec(prof, setup.mode, sdo.who)
    _map_pdo(sdo, 0x1800, 0x1A00, COB_TPDO1 + nid, (0x60410010, 0x60640020, spec.actual))
    step("RPDO1: controlword, target torque/current, synchronous")
    _map_pdo(sdo, 0x1400, 0x1600, COB_RPDO1 + nid, (0x60400010, spec.target))
    step("cycle period: 0x1006 communication cycle period, 0x60C2 interpolation period")
    sdo.write(0x1006, 0, "<I", setup.period_us)
    write_interpolation_period(sdo, setup.period_us)
    step("drive-side protection: heartbeat consumer, producer heartbeat, abort connection")
    sdo.write(0x1016, 1, "<I", (setup.master_node_id << 16) | setup.heartbeat_timeout_ms)
    sdo.write(0x1017, 0, "<H", setup.drive_heartbeat_ms)
    sdo.write(0x6007, 0, "<h", ABORT_OPTION[setup.abort_connection])
    configure_torque(sdo, prof, spec, setup, step)
    step("read-back")
    sdo.read_back(((0x6061, 0, "<b", spec.code, " to 0x6060"),))
    step("NMT operational")
    node.nmt.state = "OPERATIONAL"
    return node


def write_interpolation_period(access: ObjectAccess, period_us: int) -> None:
    """0x60C2:1 / :2 for the cycle (``interpolation_period``)."""
    value, index = interpolation_period(period_us)
    access.write(0x60C2, 1, "<B", value)
    access.write(0x60C2, 2, "<b", index)


def configure_torque(
    access: ObjectAccess,
    prof: DriveProfile,
    spec: ModeSpec,
    setup: TorqueSetup,
    step: Callable[[str], None],
) -> None:
    """What the profile says of polarity, mode and torque, the same over CAN and CoE:
    polarity 0x607E (where the profile has it; a reversed motor on a drive without it
    is refused), 0x6060 = the mode, the rated torque (written, or the drive's own read
    and compared with ``rated_torque_nm``), the maximum torque (where the profile has
    it) and the output current limit (in current mode, and on a drive without a
    maximum-torque object: then it is the drive's own torque limit)."""
    step("polarity")
    if setup.polarity and not prof.polarity:
        raise DriveSetupError(
            f"{access.who}: polarity: drives.profile {prof.name} has no 0x607E: a reversed "
            "motor is set in the vendor's tool (docs/commissioning.md), drives.polarity normal"
        )
    if setup.polarity:
        access.write(0x607E, 0, "<B", setup.polarity)
    elif prof.polarity:  # a drive without 0x607E (e.g. an EPOS2) can only run normal polarity
        access.write_unless_absent(0x607E, 0, "<B", 0)
    step("mode of operation")
    access.write(0x6060, 0, "<b", spec.code)
    step("torque limits")
    rated_nm = setup.rated_torque_nm or setup.rated_torque_mnm / 1000.0
    rated = prof.rated_torque
    if rated is not None and prof.rated_torque_written:
        # in mN·m exactly today's value; another unit from the configuration's N·m
        milli = rated.unit_si == 1e-3
        value = setup.rated_torque_mnm if milli else round(rated_nm / rated.unit_si)
        access.write(rated.index, rated.sub, rated.fmt, value)
    elif rated is not None and spec.name == "cst":  # ‰ refer to the drive's own value
        check_rated_torque(access, prof, rated_nm)
    if prof.max_torque is not None:
        m = prof.max_torque
        access.write(m.index, m.sub, m.fmt, setup.max_torque_permille)
    limit = prof.current_limit
    if limit is not None and (spec.name == "current" or prof.max_torque is None):
        # an EPOS limits current mode, and any mode where it has no 0x6072, by its
        # output current limit
        access.write(limit.index, limit.sub, limit.fmt, setup.current_limit_ma)


def expected_identity(prof: DriveProfile, product_code: int | None = None) -> Identity:
    """The profile's identity; ``product_code`` (``drives.product_code``) pins 0x1018:2."""
    ident = prof.identity
    if product_code is None:
        return ident
    return Identity(ident.vendor_id, (product_code,), 0xFFFFFFFF,
                    ident.device_type, ident.device_type_mask)  # fmt: skip


def identity_error(
    who: str, vendor: int, product: int, prof: DriveProfile, product_code: int | None = None
) -> DriveSetupError | None:
    """None if ``vendor`` / ``product`` (0x1018:1/:2, or an EtherCAT slave's SII) are
    the profile's (``product_code`` pins the product); else the error naming the drive,
    the profile and both identities, expected and found, in hex."""
    ident = expected_identity(prof, product_code)
    checked = bool(ident.product_codes)
    if vendor == ident.vendor_id and not (checked and not ident.product_matches(product)):
        return None
    return DriveSetupError(
        f"{who}: identity check: vendor id 0x{vendor:08X}, product code 0x{product:08X} "
        f"found; expected vendor id 0x{ident.vendor_id:08X}, {ident.expected_products()} "
        f"(drives.profile {prof.name}: {prof.title})"
    )


def check_identity(
    access: ObjectAccess, prof: DriveProfile, product_code: int | None = None
) -> None:
    """0x1018:1 and :2 against the profile's identity (``product_code`` pins :2 exactly),
    then 0x1000's CiA 402 profile number. A mismatch raises ``DriveSetupError`` naming
    the drive, the profile and both identities (expected and found) in hex."""
    vendor = access.read(0x1018, 1, "<I")
    product = access.read(0x1018, 2, "<I")
    error = identity_error(access.who, vendor, product, prof, product_code)
    if error is not None:
        raise error
    ident = prof.identity
    device = access.read(0x1000, 0, "<I")
    mask = ident.device_type_mask
    if device & mask != ident.device_type & mask:
        raise DriveSetupError(
            f"{access.who}: identity check: device type 0x{device:08X} is not a CiA 402 "
            f"drive (expected 0x{ident.device_type:08X} & 0x{mask:08X})"
        )


UNIT_NAMES = {1e-3: "mN·m", 1e-6: "µN·m"}


def check_rated_torque(access: ObjectAccess, prof: DriveProfile, rated_nm: float) -> None:
    """Read the drive's own rated torque (the object its ‰ refer to, set from its motor
    data in the vendor's tool) and refuse one that is not ``rated_nm`` (drives.rated_
    torque_nm) within ``RATED_TORQUE_TOLERANCE``: dmcd's ‰ would be off by that ratio.
    The error names the drive, the object, its value in its unit and in N·m, and the
    configuration's."""
    rated = prof.rated_torque
    assert rated is not None
    raw = access.read(rated.index, rated.sub, rated.fmt)
    found_nm = raw * rated.unit_si
    tolerance_nm = RATED_TORQUE_TOLERANCE * rated_nm
    if abs(found_nm - rated_nm) <= tolerance_nm:
        return
    hint = ""
    for other, unit in UNIT_NAMES.items():
        if other != rated.unit_si and abs(raw * other - rated_nm) <= tolerance_nm:
            hint = f"; read as {unit} it would match: check the unit (docs/commissioning.md)"
    unit = UNIT_NAMES.get(rated.unit_si, f"× {rated.unit_si:g} N·m")
    raise DriveSetupError(
        f"{access.who}: rated torque {rated} reads {raw} {unit} = {found_nm:.6g} N·m "
        f"(drives.profile {prof.name}), drives.rated_torque_nm is {rated_nm:.6g} N·m: set the "
        f"motor data in the vendor's tool or drives.rated_torque_nm to agree{hint}"
    )
