"""The configuration tree of dmcd: frozen, validated dataclasses, one per section.

``dmcd.config`` loads YAML into this tree and applies ``--set dotted.path=value``
overrides; each section checks its own ranges and names the field it rejects.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import Literal

from dmcd.control.loop import ControllerConfig, Mechanics
from dmcd.control.observer import Observer, ObserverConfig
from dmcd.control.split import SplitConfig
from dmcd.drives.profiles import DEFAULT_PROFILE, default_profile, profile
from dmcd.drives.profiles import PROFILES as DRIVE_PROFILES
from dmcd.drives.units import Units
from dmcd.errors import ConfigError
from dmcd.plant import CartParams
from dmcd.trajectory import PROFILES, Limits

CAN_BITRATES_BIT_S = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
"""The bit rates CiA 301 defines for CANopen (the 800 kbit/s rate is optional for a device)."""


class ByBus(str):
    """A ``drives.profile`` that no file and no ``--set`` gave: the bus's default
    (``dmcd.drives.profiles.default_profile``). It reads as the profile's name; being
    its own type, it survives ``dataclasses.replace`` (``--set drives.bus=ethercat``),
    so that the new bus picks its own default, where a name given stays as given."""

    __slots__ = ()


_A_TRANSPORT = {"can": "a CAN", "ethercat": "an EtherCAT"}
_TRANSPORT = {"can": "CAN", "ethercat": "EtherCAT"}


def _positive(name: str, value: float, unit: str) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name} must be a finite number > 0 {unit}, got {value!r}")


@dataclass(frozen=True)
class MoveConfig:
    """Bounds and profile of planned moves (SI); defaults: the seed's Figure 3 move."""

    profile: Literal["optimal", "seed"] = "optimal"
    vmax: float = 0.04
    amax: float = 0.02
    jmax: float = 0.03
    smax: float = 0.1

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ConfigError(f"profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        for name, unit in (("vmax", "m/s"), ("amax", "m/s²"), ("jmax", "m/s³"), ("smax", "m/s⁴")):
            _positive(name, getattr(self, name), unit)

    def limits(self) -> Limits:
        return Limits(vmax=self.vmax, amax=self.amax, jmax=self.jmax, smax=self.smax)


@dataclass(frozen=True)
class DrivesConfig:
    """What the controller believes of the mechanics and the drives (the real cart's data).

    ``bus``: ``virtual`` (simulated EPOS3 drives on a python-can virtual bus, in process),
    ``direct`` (the plant in memory, no bus), ``socketcan`` (the real drives on
    ``channel``, for ``dmcd run``), ``udp_multicast`` (drives in another process,
    ``dmcd sim-drives``, on the IPv4 multicast group ``channel``; only inside a private
    network namespace: ``dmcd.runtime.multicast``), ``ethercat`` (EPOS3 70/10 EtherCAT slaves
    on the network interface ``channel``, through SOEM: ``dmcd.drives.ethercat_backend``;
    ``node_ids`` are then chain positions, 1 next to the master; ``profile`` an EtherCAT
    one, by default ``epos3-ethercat``, whose one mode is cst; the slaves' SM watchdog is
    ``heartbeat_timeout_ms``; ``bitrate``, ``master_node_id``, ``master_heartbeat_ms`` and
    ``drive_heartbeat_ms`` are CAN's and unused). ``mode``: CiA 402 cyclic synchronous torque
    (``cst``, 0x6071 in ‰ of the rated torque) or maxon's current mode (``current``,
    0x2030 in mA through ``torque_constant_nm_per_a``).

    The motor's data (``rated_torque_nm``, ``torque_constant_nm_per_a``) and the limits
    (``torque_max_nm`` per motor, ``current_limit_a`` the drive's output current) must
    agree: ``torque_max_nm`` ≤ ``current_limit_a`` × ``torque_constant_nm_per_a``.
    ``polarity`` per motor (``normal`` | ``reversed``, in ``node_ids`` order): 0x607E,
    ``reversed`` for a mirror-mounted motor, so that positive torque and counts mean
    the same cart direction on both. The master's heartbeat (every
    ``master_heartbeat_ms``) is watched by the drives for ``heartbeat_timeout_ms``
    (their reaction: ``abort_connection``); ``dmcd.drives.safety`` gives the distance
    the cart can run at full torque meanwhile.
    """

    bus: Literal["virtual", "direct", "socketcan", "udp_multicast", "ethercat"] = "virtual"
    # socketcan: the interface (brought up at `bitrate` by the system); udp_multicast: the
    # IPv4 multicast group the master and `dmcd sim-drives` share, e.g. 239.74.163.2
    channel: str = "can0"
    # the bus's bit rate (bit/s): one of CAN_BITRATES_BIT_S (CiA 301); a socketcan interface is
    # brought up at it by the system, dmcd checks that the PDO traffic fits the period at it
    bitrate: int = 1_000_000
    rx_timeout_s: float = 4e-4  # a real bus: how long a cycle waits for both TPDOs
    # cycles in a row without both TPDOs (the last torques are repeated) before a fault
    max_missed_feedback: int = 3
    node_ids: tuple[int, int] = (1, 2)
    master_node_id: int = 127
    mode: Literal["cst", "current"] = "cst"
    torque_constant_nm_per_a: float = 0.025
    master_heartbeat_ms: int = 100
    drive_heartbeat_ms: int = 100
    # lenient for the embedded simulation on a non-real-time host: a master stall up to
    # 0.9 s goes unnoticed (config/cart.yaml sets the real cart's, see dmcd.drives.safety)
    heartbeat_timeout_ms: int = 1000
    abort_connection: Literal["quick_stop", "disable_voltage", "fault"] = "quick_stop"
    sdo_timeout_s: float = 0.5
    enable_timeout_cycles: int = 100
    gear_ratio: float = 5.0
    pinion_radius_m: float = 0.01
    encoder_counts_per_turn: int = 8192
    torque_max_nm: float = 0.5
    rated_torque_nm: float = 0.25
    current_limit_a: float = 20.0  # the drive's output current limit (0x6410:2 in mA)
    polarity: tuple[Literal["normal", "reversed"], Literal["normal", "reversed"]] = (
        "normal",
        "normal",
    )
    torque_delay_cycles: int = 1
    linear_scale_resolution_m: float = 0.0
    # what differs between drives (dmcd.drives.profiles): transport, identity (0x1018),
    # modes, the torque/current object and units, the rated-torque and motor-data objects.
    # Not given: it follows the bus: epos3-ethercat on ethercat, else epos3-can (dmcd's
    # EPOS3 model on CAN, the simulated drives: what every file without it has run)
    profile: str = field(default_factory=lambda: ByBus(DEFAULT_PROFILE))
    product_code: int = 0  # pins 0x1018:2 exactly (0: the profile's check)

    def __post_init__(self) -> None:
        if isinstance(self.profile, ByBus):  # none given: the bus's default (again)
            object.__setattr__(self, "profile", ByBus(default_profile(self.bus)))
        _positive("gear_ratio", self.gear_ratio, "")
        _positive("pinion_radius_m", self.pinion_radius_m, "m")
        _positive("torque_max_nm", self.torque_max_nm, "N·m")
        _positive("rated_torque_nm", self.rated_torque_nm, "N·m")
        _positive("torque_constant_nm_per_a", self.torque_constant_nm_per_a, "N·m/A")
        _positive("current_limit_a", self.current_limit_a, "A")
        if not 1 <= round(self.current_limit_a * 1000.0) <= 0xFFFF:
            raise ConfigError(
                f"current_limit_a must be in [0.001, 65.535] A (0x6410:2 is UNSIGNED16 mA), "
                f"got {self.current_limit_a!r}"
            )
        reachable_nm = self.current_limit_a * self.torque_constant_nm_per_a
        if self.torque_max_nm > reachable_nm * (1.0 + 1e-9):
            raise ConfigError(
                f"torque_max_nm ({self.torque_max_nm} N·m) must not exceed current_limit_a × "
                f"torque_constant_nm_per_a = {self.current_limit_a} A × "
                f"{self.torque_constant_nm_per_a} N·m/A = {reachable_nm:g} N·m: the drive "
                "cannot give that torque"
            )
        pol = self.polarity
        if not (isinstance(pol, tuple) and len(pol) == 2):
            raise ConfigError(f"polarity must be two entries (one per motor), got {pol!r}")
        for i, value in enumerate(pol):
            if value not in ("normal", "reversed"):
                raise ConfigError(
                    f"polarity[{i}] must be normal or reversed (0x607E of node "
                    f"{self.node_ids[i]!r}), got {value!r}"
                )
        _positive("sdo_timeout_s", self.sdo_timeout_s, "s")
        _positive("rx_timeout_s", self.rx_timeout_s, "s")
        self._check_profile()
        self._check_channel()
        if not (type(self.bitrate) is int and self.bitrate in CAN_BITRATES_BIT_S):
            raise ConfigError(
                f"bitrate must be one of the CiA 301 bit rates "
                f"{', '.join(str(b) for b in CAN_BITRATES_BIT_S)} bit/s, got {self.bitrate!r}"
            )
        ids = (*self.node_ids, self.master_node_id)
        if not all(isinstance(i, int) and 1 <= i <= 127 for i in ids) or len(set(ids)) != 3:
            raise ConfigError(
                f"node_ids {self.node_ids!r} and master_node_id {self.master_node_id!r} must be "
                "three different CANopen node ids in 1..127"
            )
        if not (isinstance(self.max_missed_feedback, int) and 1 <= self.max_missed_feedback <= 100):
            raise ConfigError(
                f"max_missed_feedback must be an integer in 1..100 cycles, "
                f"got {self.max_missed_feedback!r}"
            )
        for name in ("master_heartbeat_ms", "drive_heartbeat_ms", "heartbeat_timeout_ms"):
            value = getattr(self, name)
            if not 1 <= value <= 0xFFFF:
                raise ConfigError(f"{name} must be in 1..65535 ms, got {value!r}")
        heartbeats = self.bus not in ("ethercat", "direct")  # CAN's: none on EtherCAT
        if heartbeats and self.heartbeat_timeout_ms <= self.master_heartbeat_ms:
            raise ConfigError(
                f"heartbeat_timeout_ms ({self.heartbeat_timeout_ms}) must exceed "
                f"master_heartbeat_ms ({self.master_heartbeat_ms}), or the drives time out"
            )
        if not 1 <= self.enable_timeout_cycles <= 100_000:
            raise ConfigError(
                f"enable_timeout_cycles must be in 1..100000, got {self.enable_timeout_cycles!r}"
            )
        if not 1 <= self.encoder_counts_per_turn <= 1 << 30:
            raise ConfigError(
                f"encoder_counts_per_turn must be in [1, 2^30], got {self.encoder_counts_per_turn}"
            )
        r = self.linear_scale_resolution_m
        if not (isinstance(r, int | float) and math.isfinite(r) and 0.0 <= r <= 1e-3):
            raise ConfigError(
                f"linear_scale_resolution_m must be in [0, 1e-3] m (0 = no scale), got {r!r}"
            )
        if self.torque_delay_cycles not in (0, 1):
            raise ConfigError(
                f"torque_delay_cycles must be 0 or 1, got {self.torque_delay_cycles!r}"
            )
        if self.bus != "direct" and self.torque_delay_cycles != 1:
            raise ConfigError(
                "torque_delay_cycles must be 1 on a CAN bus (a synchronous RPDO acts at the "
                f"next SYNC), got {self.torque_delay_cycles!r}; it applies to bus: direct"
            )

    def _check_profile(self) -> None:
        """``profile`` exists, has ``mode``, fits ``bus`` (its transport; a simulated bus
        only for a simulated drive) and ``polarity``; ``product_code`` is a u32."""
        prof = profile(self.profile)
        prof.mode(self.mode)
        code = self.product_code
        if not (type(code) is int and 0 <= code <= 0xFFFFFFFF):
            raise ConfigError(
                f"product_code must be an integer in 0..0xFFFFFFFF (0x1018:2; 0 = the "
                f"profile's check), got {code!r}"
            )
        if self.bus == "direct":
            return  # the plant in memory: no drive to set up
        transport = "ethercat" if self.bus == "ethercat" else "can"
        if prof.transport != transport:
            fits = ", ".join(p.name for p in DRIVE_PROFILES.values() if p.transport == transport)
            raise ConfigError(
                f"drives.profile {prof.name} is {_A_TRANSPORT[prof.transport]} drive; "
                f"drives.bus {self.bus} is {_TRANSPORT[transport]} (a profile for it: {fits})"
            )
        if self.bus in ("virtual", "udp_multicast") and not prof.simulated:
            raise ConfigError(
                f"drives.profile {prof.name} has no simulated drive for drives.bus {self.bus}"
            )
        if "reversed" in self.polarity and not prof.polarity:
            raise ConfigError(
                f"polarity reversed needs 0x607E, which drives.profile {prof.name} has not: "
                "set the motor's direction in the vendor's tool (docs/commissioning.md)"
            )

    def _check_channel(self) -> None:
        """``channel`` as ``bus`` reads it (virtual and direct ignore it)."""
        channel = self.channel
        if self.bus == "udp_multicast":
            from dmcd.runtime.multicast import check_group

            reason = check_group(channel) if isinstance(channel, str) else "must be a string"
            if reason:
                raise ConfigError(f"channel {reason} (drives.bus is udp_multicast)")
        elif self.bus in ("socketcan", "ethercat"):
            # a Linux interface name: printable, no '/' and no white space
            if not (isinstance(channel, str) and channel and channel.isprintable()
                    and not any(c in channel for c in "/ \t")):  # fmt: skip
                what = "a CAN interface (e.g. can0"
                if self.bus == "ethercat":
                    what = "the EtherCAT network interface (e.g. eth1"
                raise ConfigError(
                    f"channel must name {what}: no '/' or spaces) for drives.bus {self.bus}, "
                    f"got {channel!r}"
                )
        elif not (isinstance(channel, str) and channel):
            raise ConfigError(f"channel must be a non-empty string, got {channel!r}")

    def units(self) -> Units:
        return Units(
            metres_per_count=self.mechanics().metres_per_count,
            rated_torque_nm=self.rated_torque_nm,
            torque_constant_nm_per_a=self.torque_constant_nm_per_a,
        )

    def mechanics(self) -> Mechanics:
        n, d = self.gear_ratio, self.pinion_radius_m
        return Mechanics(
            metres_per_count=2.0 * math.pi * d / (n * self.encoder_counts_per_turn),
            force_per_torque=n / d,
            torque_max_nm=self.torque_max_nm,
            scale_resolution_m=self.linear_scale_resolution_m,
        )


@dataclass(frozen=True)
class SimulationConfig:
    """How ``dmcd simulate`` judges a run (on the plant's true cart position)."""

    settle_tolerance_m: float = 3e-6
    standstill_window_s: float = 0.5
    after_move_s: float = 1.0

    def __post_init__(self) -> None:
        _positive("settle_tolerance_m", self.settle_tolerance_m, "m")
        _positive("standstill_window_s", self.standstill_window_s, "s")
        if not (math.isfinite(self.after_move_s) and self.after_move_s >= 0.0):
            raise ConfigError(f"after_move_s must be ≥ 0 s, got {self.after_move_s!r}")


@dataclass(frozen=True)
class DaemonConfig:
    """How ``dmcd run`` serves: socket, soft limits, real-time set-up (best effort)."""

    socket_path: str = ""  # empty: $DMCD_SOCKET, else $XDG_RUNTIME_DIR/dmcd.sock, else /run/dmcd
    soft_min_m: float = -1.0
    soft_max_m: float = 1.0
    start_position_m: float = 0.0  # the simulated cart's start (simulated drives only)
    # the coordinate is known at start-up (the simulator's is); false on a real cart, whose
    # incremental encoders start from 0 wherever it stands: moves wait for set_position
    homed_at_start: bool = True
    fifo_priority: int = 80  # 0: leave the scheduler alone
    lock_memory: bool = True
    settle_window_s: float = 0.05  # "settled": within the tolerance this long
    # flight recordings: empty = $STATE_DIRECTORY (systemd), else $XDG_STATE_HOME/dmcd,
    # else ~/.local/state/dmcd
    state_dir: str = ""
    recorder_seconds: float = 10.0  # the flight recorder's span of per-cycle telemetry
    log_queue_lines: int = 1024  # log lines waiting for the writer; beyond: dropped, counted

    def __post_init__(self) -> None:
        for name in ("soft_min_m", "soft_max_m", "start_position_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise ConfigError(f"{name} must be a finite position in m, got {v!r}")
        if not self.soft_min_m < self.soft_max_m:
            raise ConfigError(
                f"soft_min_m ({self.soft_min_m}) must be below soft_max_m ({self.soft_max_m})"
            )
        if not isinstance(self.homed_at_start, bool):
            raise ConfigError(f"homed_at_start must be true or false, got {self.homed_at_start!r}")
        if not 0 <= self.fifo_priority <= 99:
            raise ConfigError(
                f"fifo_priority must be in 0..99 (0 = off), got {self.fifo_priority!r}"
            )
        _positive("settle_window_s", self.settle_window_s, "s")
        if not isinstance(self.state_dir, str):
            raise ConfigError(f"state_dir must be a directory path, got {self.state_dir!r}")
        r = self.recorder_seconds
        if not (isinstance(r, int | float) and 0.1 <= r <= 600.0):
            raise ConfigError(f"recorder_seconds must be in [0.1, 600] s, got {r!r}")
        q = self.log_queue_lines
        if not (isinstance(q, int) and not isinstance(q, bool) and 1 <= q <= 1_000_000):
            raise ConfigError(f"log_queue_lines must be an integer in 1..1000000, got {q!r}")


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits the supervisor checks every cycle (SI), and the quick stop it plans.

    The following-error limit is ``min_ferror_m`` at standstill, rising linearly with the
    reference speed to ``ferror_m`` at ``move.vmax`` (LinuxCNC's MIN_FERROR and FERROR).
    """

    min_ferror_m: float = 0.5e-3
    ferror_m: float = 2e-3
    saturation_s: float = 0.5  # the force at its limit this long without a break
    max_speed_m_s: float = 0.5  # an encoder step that implies more is garbage
    max_disagreement_m: float = 1e-3  # the two motors apart by more: backlash+deflection≈0.7 mm
    frozen_cycles: int = 20  # an encoder unchanged this long while the reference moves
    frozen_speed_m_s: float = 5e-3  # "moves": at least this fast
    drive_heartbeat_factor: float = 2.5  # a drive's heartbeat lost after this × its period
    # this many deadlines skipped within that many cycles: the cycle is failing. The
    # defaults suit the simulation on a non-real-time host (a single stall under 0.4 s
    # passes, as the simulated drives' heartbeat consumers do; a host that loses 40 % of
    # its deadlines does not); config/cart.yaml sets the real cart's 100 within 1000
    overrun_skipped: int = 400
    overrun_window_cycles: int = 1000
    quickstop_amax: float = 0.2  # the planned quick stop's limits (vmax is move.vmax)
    quickstop_jmax: float = 2.0
    quickstop_smax: float = 50.0

    def __post_init__(self) -> None:
        for name, unit in (
            ("min_ferror_m", "m"), ("ferror_m", "m"), ("saturation_s", "s"),
            ("max_speed_m_s", "m/s"), ("max_disagreement_m", "m"),
            ("frozen_speed_m_s", "m/s"), ("drive_heartbeat_factor", ""),
            ("quickstop_amax", "m/s²"), ("quickstop_jmax", "m/s³"), ("quickstop_smax", "m/s⁴"),
        ):  # fmt: skip
            _positive(name, getattr(self, name), unit)
        if not self.min_ferror_m <= self.ferror_m:
            raise ConfigError(
                f"min_ferror_m ({self.min_ferror_m}) must not exceed ferror_m ({self.ferror_m})"
            )
        for name in ("frozen_cycles", "overrun_skipped", "overrun_window_cycles"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 1_000_000):
                raise ConfigError(f"{name} must be an integer in 1..1000000 cycles, got {v!r}")


@dataclass(frozen=True)
class IdentifyConfig:
    """The test motion of ``dmcd identify`` (docs/identify.md), SI; torques are per motor
    at the motor (N·m), forces at the cart (N).

    ``travel_m``: the window, centred on the start, that the whole motion stays in (it
    must lie inside the daemon's soft limits). ``preload_nm``: the opposed torques the
    backlash phase squeezes the cart with (≥ 2 levels: the gap is the fit at zero
    preload, the contact stiffness its slope). ``contact_nm``: what closes the gaps before
    a breakaway ramp. ``probe_fraction``: the swinging motor's force in the gap phase as a
    fraction of the static friction found (the cart must stay stuck). ``speeds_m_s``: the
    cruise speeds of the velocity runs, in order (≥ 2, each way; the moving mass comes
    from the changes between them).
    """

    travel_m: float = 0.1
    preload_nm: tuple[float, ...] = (0.01, 0.02, 0.04, 0.06, 0.08, 0.1)
    ramp_s: float = 0.05  # between two torque levels of the backlash phase
    hold_s: float = 0.15  # each preload level held this long ...
    average_s: float = 0.05  # ... its last part averaged
    contact_nm: float = 0.0005
    ramp_n_per_s: float = 5.0  # the breakaway ramp of the total force
    breakaway_max_n: float = 40.0  # no breakaway below this: refused as a stuck cart
    breakaway_counts: int = 3  # motion beyond the gear deflection that counts as breakaway
    settle_s: float = 0.3  # a motor swung across its gap comes to rest in this
    probe_fraction: float = 0.3
    speeds_m_s: tuple[float, ...] = (0.01, 0.04, 0.025)
    cruise_s: float = 0.3
    transition_s: float = 0.06  # from one cruise speed to the next (raised cosine)

    def __post_init__(self) -> None:
        for name, unit in (
            ("travel_m", "m"), ("ramp_s", "s"), ("hold_s", "s"), ("average_s", "s"),
            ("contact_nm", "N·m"), ("ramp_n_per_s", "N/s"), ("breakaway_max_n", "N"),
            ("settle_s", "s"), ("cruise_s", "s"), ("transition_s", "s"),
        ):  # fmt: skip
            _positive(name, getattr(self, name), unit)
        if self.average_s > self.hold_s:
            raise ConfigError(
                f"average_s ({self.average_s} s) must not exceed hold_s ({self.hold_s} s)"
            )
        for name, unit in (("preload_nm", "N·m"), ("speeds_m_s", "m/s")):
            values = getattr(self, name)
            if not (isinstance(values, tuple) and len(values) >= 2):
                raise ConfigError(f"{name} must list at least 2 values in {unit}, got {values!r}")
            for i, value in enumerate(values):
                _positive(f"{name}[{i}]", value, unit)
            if len(set(values)) != len(values):
                raise ConfigError(f"{name} must list different values, got {values!r}")
        c = self.breakaway_counts
        if not (isinstance(c, int) and not isinstance(c, bool) and 1 <= c <= 1000):
            raise ConfigError(f"breakaway_counts must be an integer in 1..1000, got {c!r}")
        f = self.probe_fraction
        if not (isinstance(f, int | float) and 0.0 < f < 0.5):
            raise ConfigError(
                f"probe_fraction must be in (0, 0.5) (both motors push one way at twice it: "
                f"the cart must stay stuck), got {f!r}"
            )


@dataclass(frozen=True)
class Config:
    """The whole configuration; ``period_s`` is the control period."""

    period_s: float = 1e-3
    move: MoveConfig = field(default_factory=MoveConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    plant: CartParams = field(default_factory=CartParams)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)

    def __post_init__(self) -> None:
        p = self.period_s
        if not (isinstance(p, float | int) and math.isfinite(p) and 1e-5 <= p <= 0.1):
            raise ConfigError(f"period_s must be in [1e-5, 0.1] s, got {p!r}")
        drives = self.drives
        if drives.bus != "direct":  # the drives are told the period: 0x1006 µs, 0x60C2
            from dmcd.drives.epos3 import interpolation_period

            period_us = round(p * 1e6)
            try:
                if abs(period_us - p * 1e6) > 1e-6:
                    raise ValueError("not a whole number of µs")
                interpolation_period(period_us)
            except ValueError as exc:
                raise ConfigError(
                    f"period_s = {p!r} s cannot be given to the drives (0x1006 in whole µs, "
                    f"0x60C2 as 1..255 × 10^-3..10^-6 s): {exc}"
                ) from exc
        try:  # the observer's bounds depend on the period
            Observer(self.observer, p)
        except ConfigError as exc:
            raise ConfigError(f"observer.{exc}") from exc
        if self.controller.position_source == "scale" and drives.linear_scale_resolution_m <= 0:
            raise ConfigError(
                "controller.position_source: scale needs drives.linear_scale_resolution_m > 0 "
                "(the cart's linear scale)"
            )
        if self.controller.position_source == "scale" and drives.bus != "direct":
            raise ConfigError(
                "controller.position_source: scale needs drives.bus: direct (no object of the "
                "drives carries a linear scale on the CAN bus yet)"
            )
        if self.split.enabled and self.split.eps_bw >= 2.0 * drives.torque_max_nm:
            raise ConfigError(
                f"split.eps_bw must be < 2·drives.torque_max_nm = {2.0 * drives.torque_max_nm:g} "
                f"N·m (each motor carries half the preload), got {self.split.eps_bw!r}"
            )


AXIS_NAME = re.compile(r"[a-z][a-z0-9_]{0,15}")
"""An axis name: what `dmcdctl --axis`, `move x=0.1` and the status's ``axes`` use."""
AXIS_DAEMON_KEYS = ("soft_min_m", "soft_max_m", "start_position_m", "homed_at_start")
"""The ``daemon`` keys an axis may set itself; the rest of ``daemon`` is machine-wide."""


@dataclass(frozen=True)
class MachineSection:
    """Machine-wide behaviour of the axes. ``fault_policy``: ``all``: a fault on one axis
    stops every axis (the safe default where the axes carry one load); ``axis``: only the
    faulted axis stops, the others keep their moves."""

    fault_policy: Literal["all", "axis"] = "all"

    def __post_init__(self) -> None:
        if self.fault_policy not in ("all", "axis"):
            raise ConfigError(f"fault_policy must be all or axis, got {self.fault_policy!r}")


@dataclass(frozen=True)
class AxisConfig:
    """One DMC pair: its name and its full single-axis Config (the top-level defaults merged
    with its ``axes:`` entry)."""

    name: str
    config: Config

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and AXIS_NAME.fullmatch(self.name)):
            raise ConfigError(
                f"name must be 1 to 16 of a-z, 0-9, _ starting with a letter "
                f"([a-z][a-z0-9_]{{0,15}}), got {self.name!r}"
            )


def bus_label(bus: tuple[str, str]) -> str:
    """``virtual vcan0``: a bus as the messages name it."""
    return f"{bus[0]} {bus[1]}"


def _bus_of(axis: AxisConfig) -> tuple[str, str]:
    d = axis.config.drives
    return ("direct", axis.name) if d.bus == "direct" else (d.bus, d.channel)


def bus_groups(mc: MachineConfig) -> dict[tuple[str, str], list[str]]:
    """The axes per bus, in axis order: key ``(drives.bus, drives.channel)``; a ``direct`` axis
    (no bus) is its own group keyed ``("direct", name)``."""
    groups: dict[tuple[str, str], list[str]] = {}
    for axis in mc.axes:
        groups.setdefault(_bus_of(axis), []).append(axis.name)
    return groups


@dataclass(frozen=True)
class MachineConfig:
    """Every axis of one machine, run in one cycle (``dmcd.machine_config`` loads it).

    ``base`` is the top-level sections: the defaults of every axis and where the
    machine-wide keys (``period_s``, ``daemon`` but its per-axis keys) live; every axis's
    machine-wide keys are the base's.
    """

    base: Config
    axes: tuple[AxisConfig, ...]
    machine: MachineSection = field(default_factory=MachineSection)

    @property
    def period_s(self) -> float:
        return self.base.period_s

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    def axis(self, name: str) -> AxisConfig:
        for axis in self.axes:
            if axis.name == name:
                return axis
        raise ConfigError(f"unknown axis {name!r}; known axes: {', '.join(self.names)}")

    def __post_init__(self) -> None:
        if not (isinstance(self.axes, tuple) and self.axes):
            raise ConfigError(f"axes must be a non-empty list of axes, got {self.axes!r}")
        seen: dict[str, int] = {}
        for i, axis in enumerate(self.axes):
            if axis.name in seen:
                first = seen[axis.name]
                raise ConfigError(
                    f"axes[{i}] ({axis.name}): name {axis.name!r} is already axes[{first}]'s; "
                    "axis names must be unique"
                )
            seen[axis.name] = i
            self._check_machine_wide(i, axis)
        self._check_buses()

    def _check_machine_wide(self, i: int, axis: AxisConfig) -> None:
        """The period and the daemon's machine-wide keys: one value for the whole machine."""
        wide = [("period_s", self.base.period_s, axis.config.period_s)]
        wide += [
            (f"daemon.{f.name}", getattr(self.base.daemon, f.name),
             getattr(axis.config.daemon, f.name))
            for f in fields(DaemonConfig)
            if f.name not in AXIS_DAEMON_KEYS
        ]  # fmt: skip
        for key, machine_value, value in wide:
            if value != machine_value:
                raise ConfigError(
                    f"axes[{i}] ({axis.name}): {key} ({value!r}) differs from the machine's "
                    f"({machine_value!r}): {key} is machine-wide, set it at the top level"
                )

    def _check_buses(self) -> None:
        groups = bus_groups(self)
        kinds = {axis.name: axis.config.drives.bus for axis in self.axes}
        direct = [n for n, k in kinds.items() if k == "direct"]
        can = [n for n, k in kinds.items() if k != "direct"]
        if direct and can:
            raise ConfigError(
                f"axes {direct[0]} (drives.bus: direct) and {can[0]} (drives.bus: "
                f"{kinds[can[0]]}): a direct axis (the plant in memory, no bus) cannot share "
                "a machine with CAN buses; make every axis direct or none"
            )
        for bus, names in groups.items():
            if bus[0] == "direct" or len(names) < 2:
                continue
            drives = {n: self.axis(n).config.drives for n in names}
            where = f"axes {', '.join(names)} share bus {bus_label(bus)}"
            for key in ("bitrate", "master_node_id", "master_heartbeat_ms"):
                values = {n: getattr(d, key) for n, d in drives.items()}
                if len(set(values.values())) > 1:
                    shown = ", ".join(f"{n}: {v!r}" for n, v in values.items())
                    raise ConfigError(
                        f"{where}: drives.{key} differs ({shown}); the axes on one bus must "
                        "agree on it (one master, one bit rate per bus)"
                    )
            owner: dict[int, str] = {}
            for n, d in drives.items():
                for node in d.node_ids:
                    if node in owner:
                        raise ConfigError(
                            f"{where}: drives.node_ids: node {node} is both {owner[node]}'s and "
                            f"{n}'s; node ids must be unique on a bus"
                        )
                    owner[node] = n
            master = next(iter(drives.values())).master_node_id
            if master in owner:
                raise ConfigError(
                    f"{where}: drives.master_node_id {master} is a drive's node id "
                    f"({owner[master]}'s drives.node_ids); the master needs an id of its own"
                )


def machine_of(config: Config) -> MachineConfig:
    """Any single-axis Config as the machine of the one axis ``x``."""
    return MachineConfig(base=config, axes=(AxisConfig("x", config),), machine=MachineSection())
