"""Drive profiles: what differs between the drives dmcd sets up (``drives.profile``).

A profile names the transport, the identity the drive must report (0x1018:1 vendor id,
0x1018:2 product code, 0x1000 device type), the torque modes it has and, per mode, the
object that carries the command and its unit, the rated-torque object (written by dmcd,
or only read and checked) and the motor-data objects (current limit, torque constant).
The master's set-up (``dmcd.drives.epos3.configure`` over CAN,
``dmcd.drives.ethercat_backend.configure_slave`` over CoE, both through
``dmcd.drives.epos3.configure_torque``) and the simulated drives (``dmcd.sim``, and
``dmcd.sim.ethercat.objects`` for the EtherCAT dictionary) read it, so that they cannot
disagree.

Where each fact comes from (docs/commissioning.md "Sources" has the full list):

- [XDC] an EPOS Studio export of a real EPOS3 70/10 EtherCAT's dictionary, public on
  GitHub (``EPOS3_Maxon_Spindel_MaschineM3_24_01_2017.xdc``, productName EPOS3): 0x1000 =
  0x00020192, 0x1018:1 = 0x000000FB, 0x1018:2 = 0x64400000, 0x2030 "Current Mode Setting
  Value" INT16 not PDO-mappable, 0x2076 "Rated Torque" UNSIGNED32 read-only, 0x6410:1
  "Nominal Current Limit" and :2 "Output Current Limit" UNSIGNED16, :6 "Motor Torque
  Constant" UNSIGNED32, 0x6502 = 0x000003E5 (CST, bit 9, among them); no 0x6072, 0x6076
  or 0x607E in it. Its own values fix the units: 0x6410:1 = 7580 (mA) × 0x6410:6 =
  13600 (µN·m/A) / 1000 = 103088 = 0x2076 (µN·m).
- [EPOS4-ID] the EPOS4 firmware specification's Table 6-66 "Definition of hardware
  version", as transcribed by a public EPOS4 CANopen library (EposLib, its
  ``Identity.cpp``): 0x1018:2 = hardware version << 16 | application number; two
  independent EtherCAT sources agree (an ESI "EPOS4 Micro 24/5 EtherCAT" ProductCode
  #x69500000 and ``EPFLXplore/Xcontrol`` ``set_Id("EPOS4", 0xfb, 0x69500000)``).
- [EPOS4-FW] a public EPOS4 CANopen utility that follows the EPOS4 firmware
  specification section by section: 0x3001 motor data :1 nominal current (mA), :2 output
  current limit (mA), :3 pole pairs, :4 thermal time constant winding, :5 torque constant
  (§6.2.53); 0x6071 target torque in ‰ of the motor rated torque 0x6076 (§6.2.111), and
  0x6076 = nominal current × torque constant (§6.2.112), which it gives in mN·m.
  dmcd's earlier notes (docs/canopen.md) say µN·m. The unit is NOT settled here: dmcd
  only reads 0x6076 on an EPOS4 and refuses a value that is not the configured rated
  torque in the profile's unit (and says what it would be in the other).
- [EPOS2] the EPOS2 firmware specification (Edition November 2017, §8.2.1) as cited by
  ``BURC-Agrobot/epos2-emulator``: 0x1000 = 0x00020192; maxon's current mode −3 with
  0x2030 current mode setting value in mA (libEPOS, the EPOS2 firmware specification
  Oct 2014 it cites; ``RIVeR-Lab/epos_hardware`` issue #25: "current profile" on an EPOS2,
  no torque mode). The EPOS2's product code was NOT found in a public source: the
  profile does not check it (``drives.product_code`` pins one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dmcd.errors import ConfigError

VENDOR_MAXON = 0x000000FB
DEVICE_TYPE_CIA402_SERVO = 0x00020192  # 0x1000: profile 402 (low word), servo (0x0002)
MODE_CST = 10
MODE_CURRENT = -3

Transport = Literal["can", "ethercat"]
ModeName = Literal["cst", "current"]


@dataclass(frozen=True)
class Identity:
    """What 0x1018 and 0x1000 must read. ``product_codes`` empty: not checked (unknown);
    a drive matches when ``found & product_mask`` equals one of them ``& product_mask``."""

    vendor_id: int
    product_codes: tuple[int, ...]
    product_mask: int = 0xFFFFFFFF
    device_type: int = DEVICE_TYPE_CIA402_SERVO
    device_type_mask: int = 0x0000FFFF  # the profile number (402); the type bits vary

    def product_matches(self, found: int) -> bool:
        mask = self.product_mask
        return any(found & mask == code & mask for code in self.product_codes)

    def expected_products(self) -> str:
        """The product codes accepted, in hex, as an error message names them."""
        if not self.product_codes:
            return "any product code"
        if self.product_mask != 0xFFFFFFFF:
            codes = ", ".join(f"0x{c & self.product_mask:08X}" for c in self.product_codes)
            return f"product code & 0x{self.product_mask:08X} in ({codes})"
        return "product code " + " or ".join(f"0x{c:08X}" for c in self.product_codes)


@dataclass(frozen=True)
class ModeSpec:
    """One torque mode: 0x6060's value, the command object (RPDO) and the feedback one
    (TPDO), each as a PDO mapping word ``index << 16 | sub << 8 | bits``, and the unit."""

    name: ModeName
    code: int  # 0x6060 / 0x6061
    target: int  # RPDO1 entry 2
    actual: int  # TPDO1 entry 3
    unit: Literal["permille_of_rated", "mA"]


CST = ModeSpec("cst", MODE_CST, 0x60710010, 0x60770010, "permille_of_rated")
"""CiA 402 cyclic synchronous torque: 0x6071 target / 0x6077 actual, INT16 ‰ of rated."""
CURRENT = ModeSpec("current", MODE_CURRENT, 0x20300010, 0x60780010, "mA")
"""maxon current mode: 0x2030 current mode setting value / 0x6078 current actual, mA."""


@dataclass(frozen=True)
class ObjectRef:
    """An object, its SDO format (``struct``) and its unit in SI (per count)."""

    index: int
    sub: int
    fmt: str
    unit_si: float  # N·m per count for a torque, A for a current, N·m/A for Kt

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.sub}"


@dataclass(frozen=True)
class DriveProfile:
    """What differs between drives (see the module docstring for the sources).

    ``rated_torque``: the object ‰ refers to; ``rated_torque_written`` True: dmcd writes
    it (dmcd's EPOS3 model), False: it is the drive's own motor data (set with EPOS
    Studio) and dmcd reads it and refuses a value that is not ``drives.rated_torque_nm``
    within ``RATED_TORQUE_TOLERANCE``. ``max_torque`` 0x6072 (‰, written) where the drive
    has it. ``current_limit`` (the drive's output current limit) is written in current
    mode, and in every mode on a drive without ``max_torque``: then it is the drive's
    own torque limit beside dmcd's clamp. ``torque_constant`` is where the drive keeps
    Kt (not written by dmcd).
    ``polarity`` 0x607E where the drive has it (else only normal polarity is possible
    from dmcd; a reversed motor is then set in EPOS Studio). ``heartbeat``: CiA 301
    heartbeat consumer/producer (CAN); EtherCAT has the SM watchdog instead.
    """

    name: str
    title: str
    transport: Transport
    identity: Identity
    modes: tuple[ModeSpec, ...]
    rated_torque: ObjectRef | None
    rated_torque_written: bool
    max_torque: ObjectRef | None
    current_limit: ObjectRef | None
    torque_constant: ObjectRef | None
    polarity: bool
    heartbeat: bool
    simulated: bool  # dmcd.sim has a drive for it (CAN)

    def mode(self, name: str) -> ModeSpec:
        """The mode ``name`` (``drives.mode``); ``ConfigError`` naming the allowed ones."""
        for spec in self.modes:
            if spec.name == name:
                return spec
        allowed = ", ".join(m.name for m in self.modes)
        raise ConfigError(
            f"drives.mode {name!r} is not a mode of drives.profile {self.name} "
            f"({self.title}); allowed: {allowed}"
        )


RATED_TORQUE_TOLERANCE = 0.01
"""A drive's own rated torque (read) may differ from drives.rated_torque_nm by 1 %: its
value is nominal current × torque constant rounded to the object's unit."""

_MNM = 1e-3
_UNM = 1e-6
_MA = 1e-3

EPOS4_CAN_HARDWARE = (
    0x6A50,  # EPOS4 Disk 60/8
    0x6B50,  # EPOS4 Disk 60/12
    0x6851,  # EPOS4 Micro 24/1.5 CAN
    0x6850,  # EPOS4 Micro 24/5 CAN
    0x6050,  # EPOS4 Module/Compact 24/1.5
    0x6150,  # EPOS4 Module/Compact 50/5
    0x6551,  # EPOS4 Module/Compact 50/8
    0x6552,  # EPOS4 Module/Compact 50/15
    0x6553,  # EPOS4 Module/Compact 60/20
    0x6350,  # EPOS4 50/5
    0x6450,  # EPOS4 70/15
)
"""[EPOS4-ID] Table 6-66: the hardware versions with a CAN port (the Micro EtherCAT
variants 0x6950/0x6951 left out); 0x1018:2's high word."""

PROFILES: dict[str, DriveProfile] = {
    p.name: p
    for p in (
        DriveProfile(
            # dmcd's CANopen model of the EPOS3 70/10 (eds/epos3.eds) on CAN: today's set-up,
            # bit for bit, plus the product code read. The real EPOS3 70/10 is EtherCAT
            # only; this profile is the simulated drives' and a CiA 402 drive's with the
            # generic objects (0x6072, 0x6076 in mN·m, 0x607E).
            name="epos3-can",
            title="EPOS3 70/10 object model on CANopen (dmcd's simulated drives)",
            transport="can",
            identity=Identity(VENDOR_MAXON, (0x64400000,)),
            modes=(CST, CURRENT),
            rated_torque=ObjectRef(0x6076, 0, "<I", _MNM),  # CiA 402's generic unit
            rated_torque_written=True,
            max_torque=ObjectRef(0x6072, 0, "<H", 0.001),  # ‰ of rated
            current_limit=ObjectRef(0x6410, 2, "<H", _MA),
            torque_constant=ObjectRef(0x6410, 6, "<I", _UNM),  # µN·m/A, as [XDC]
            polarity=True,
            heartbeat=True,
            simulated=True,
        ),
        DriveProfile(
            name="epos3-ethercat",
            title="maxon EPOS3 70/10 EtherCAT (CoE), the seed's cart",
            transport="ethercat",
            identity=Identity(VENDOR_MAXON, (0x64400000,)),  # [XDC], CANOPEN.md
            modes=(CST,),  # 0x2030 is not PDO-mappable [XDC]: no current mode in the cycle
            rated_torque=ObjectRef(0x2076, 0, "<I", _UNM),  # read-only, µN·m [XDC]
            rated_torque_written=False,
            max_torque=None,  # no 0x6072 in [XDC]: dmcd's own clamp + 0x6410:2 limit
            current_limit=ObjectRef(0x6410, 2, "<H", _MA),
            torque_constant=ObjectRef(0x6410, 6, "<I", _UNM),
            polarity=False,  # no 0x607E in [XDC]: EPOS Studio's direction setting
            heartbeat=False,  # the SM watchdog (0x0400/0x0420) instead
            simulated=False,  # no CAN simulation; dmcd.sim.ethercat has its slaves
        ),
        DriveProfile(
            name="epos4-can",
            title="maxon EPOS4 on CANopen",
            transport="can",
            identity=Identity(
                VENDOR_MAXON, tuple(hw << 16 for hw in EPOS4_CAN_HARDWARE), 0xFFFF0000
            ),
            modes=(CST,),
            rated_torque=ObjectRef(0x6076, 0, "<I", _UNM),  # µN·m: unsettled, read only
            rated_torque_written=False,
            max_torque=ObjectRef(0x6072, 0, "<H", 0.001),
            current_limit=ObjectRef(0x3001, 2, "<I", _MA),  # [EPOS4-FW] §6.2.53
            torque_constant=ObjectRef(0x3001, 5, "<I", _UNM),
            polarity=True,
            heartbeat=True,
            simulated=True,
        ),
        DriveProfile(
            name="epos2-can",
            title="maxon EPOS2 on CANopen (current mode only)",
            transport="can",
            identity=Identity(VENDOR_MAXON, ()),  # product code: not found, not checked
            modes=(CURRENT,),  # no CST on the EPOS2 [EPOS2]
            rated_torque=None,
            rated_torque_written=False,
            max_torque=None,
            current_limit=ObjectRef(0x6410, 2, "<H", _MA),
            torque_constant=None,  # dmcd converts with drives.torque_constant_nm_per_a
            polarity=False,
            heartbeat=True,
            simulated=True,
        ),
    )
}
"""Every profile, by name (frozen dataclasses; do not mutate the dict)."""

DEFAULT_PROFILE = "epos3-can"
"""Today's set-up: every configuration on a CAN bus without ``drives.profile`` keeps it."""

DEFAULT_ETHERCAT_PROFILE = "epos3-ethercat"
"""What a configuration on ``drives.bus: ethercat`` without ``drives.profile`` gets: the
EPOS3 70/10 EtherCAT, the one drive dmcd's EtherCAT master was written for."""


def default_profile(bus: str) -> str:
    """The profile of a configuration that names none: it follows ``drives.bus``."""
    return DEFAULT_ETHERCAT_PROFILE if bus == "ethercat" else DEFAULT_PROFILE


def profile(name: str) -> DriveProfile:
    """The profile ``name``; ``ConfigError`` naming the allowed ones."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        allowed = ", ".join(PROFILES)
        raise ConfigError(f"drives.profile must be one of {allowed}, got {name!r}") from None
