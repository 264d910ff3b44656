"""Opening the drive backend a configuration names: the plant in memory, or a CAN bus.

``virtual``: a python-can virtual bus (a fresh channel per run) with two simulated EPOS3
drives on the same plant, set up over SDO by the master exactly as real drives would be,
then run in lockstep: the drives process their frames right after each SYNC, in the
caller's thread, so a run is bit-for-bit repeatable. Their clock is the master's cycle
time: when the master skips deadlines, the plant advances by the periods that passed.

``open_backend`` opens one axis (a pair alone on its bus: the single-axis runner and
``dmcd simulate``); ``open_machine`` opens every axis of a machine, the axes that name
the same bus sharing it (``dmcd.drives.canopen_backend.CanBus``).
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from dmcd.drives import startup
from dmcd.drives.canopen_backend import BusHold, CanBus, CanopenDrives, PairSetup
from dmcd.drives.direct import DirectBus, DirectDrives
from dmcd.drives.epos3 import POLARITY_REVERSED, DriveSetupError, Epos3Setup
from dmcd.drives.ethercat_backend import EcatSetup, EthercatBus, EthercatDrives, EthercatHold
from dmcd.drives.interface import DriveBus, DrivePair
from dmcd.drives.sdo_setup import configure_nodes
from dmcd.drives.startup import Pacer, StartupKeeper
from dmcd.errors import ConfigError
from dmcd.plant import Cart
from dmcd.runtime.clock import clock_nanosleep_sleeper, relative_sleeper
from dmcd.schema import Config
from dmcd.sim import SimDriveConfig, SimulatedCart
from dmcd.sim.channel import SimulatedChannel
from dmcd.sim.virtual import open_virtual


class SafeLog(can.Listener):
    """A log writer that can never break the cycle or the set-up: a frame it cannot write
    is counted, not raised; a channel that is not a number is dropped (a virtual bus
    names it by a string; a machine's log numbers its buses: ``OnChannel``)."""

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer
        self.errors = 0
        # set-up logs from two threads (the Notifier's and the master's): one at a time
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self._write(msg)

    def _write(self, msg: can.Message) -> None:
        try:
            self.writer.on_message_received(
                can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                            is_extended_id=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                            is_remote_frame=msg.is_remote_frame, dlc=msg.dlc, data=msg.data,
                            is_rx=msg.is_rx, check=False,
                            channel=msg.channel if type(msg.channel) is int else None)
            )  # fmt: skip
        except Exception:
            self.errors += 1

    def stop(self) -> None:
        pass  # the writer is stopped by the backend's closer


@dataclass
class Backend:
    """An open backend: the drives, the simulated plant (the truth), and how to close."""

    drives: DrivePair
    cart: Cart | None  # the simulated plant; None on a real bus
    closer: ExitStack
    bus: CanopenDrives | EthercatDrives | None = None
    sim: SimulatedCart | None = None

    def report(self) -> dict[str, int]:
        """Log what grew on the bus since the last report (between cycles, never in one)."""
        if self.bus is None:
            return {}
        grown = self.bus.report_anomalies()
        if self.sim is not None:
            counters = {"sim_malformed_frames": self.sim.malformed_frames,
                        "sim_unknown_frames": self.sim.unknown_frames,
                        "sim_handler_errors": self.sim.handler_errors}  # fmt: skip
            for name, value in counters.items():
                self.bus.anomalies[name] = value
            grown.update(self.bus.report_anomalies())
        return grown

    def close(self) -> None:
        try:
            self.drives.close()
        finally:
            self.closer.close()


def open_log(canlog: str | None, stack: ExitStack) -> SafeLog | None:
    """python-can's writer for ``canlog`` (format by suffix), closed with the backend."""
    if canlog is None:
        return None
    writer = can.Logger(canlog)
    stack.callback(writer.stop)
    return SafeLog(writer)


STARTUP_HOLD_S = 10.0
"""On a real bus: how long the start-up hold cycles go on without the cycle taking over
(a start-up that hangs longer stops the heartbeat: the drives react as to a dead master)."""


def setups(config: Config) -> list[Epos3Setup]:
    """What each drive is set up with, in ``node_ids`` order (``drives.polarity`` too)."""
    d = config.drives
    units = d.units()
    return [
        Epos3Setup(
            node_id=node_id,
            mode=d.mode,
            master_node_id=d.master_node_id,
            heartbeat_timeout_ms=d.heartbeat_timeout_ms,
            drive_heartbeat_ms=d.drive_heartbeat_ms,
            abort_connection=d.abort_connection,
            rated_torque_mnm=units.rated_torque_mnm,
            max_torque_permille=units.max_torque_permille(d.torque_max_nm),
            current_limit_ma=round(d.current_limit_a * 1000.0),
            sdo_timeout_s=d.sdo_timeout_s,
            period_us=round(config.period_s * 1e6),
            polarity=POLARITY_REVERSED if polarity == "reversed" else 0,
            profile=d.profile,
            rated_torque_nm=d.rated_torque_nm,
            product_code=d.product_code or None,
        )
        for node_id, polarity in zip(d.node_ids, d.polarity, strict=True)
    ]


def open_backend(
    config: Config,
    x0_m: float,
    canlog: str | None = None,
    progress: Callable[[str], None] | None = None,
    enable_drives: bool = True,
) -> Backend:
    """The configured backend, set up and enabled, holding zero torque.

    ``enable_drives=False``: set up only; the caller enables with :func:`start_drives`
    right before its first cycle (the daemon: after its heavy start-up work, so that no
    full garbage collection holding the GIL stalls the heartbeat once it has begun)."""
    d = config.drives
    period = config.period_s
    stack = ExitStack()
    if d.bus == "direct":
        direct = DirectDrives(config.plant, x0_m, period, d.torque_delay_cycles)
        return Backend(direct, direct.cart, stack)
    if d.bus in ("socketcan", "udp_multicast"):
        return _open_real_bus(config, stack, canlog, progress, enable_drives)
    if d.bus == "ethercat":
        return _open_ethercat(config, stack, progress, enable_drives)
    try:
        # no trailing digits: python-can's log writers read those as a channel number
        channel = f"dmcd-sim-{uuid.uuid4().hex}-virtual"
        master_bus = open_virtual(channel)
        stack.callback(master_bus.shutdown)
        sim_bus = open_virtual(channel)
        stack.callback(sim_bus.shutdown)
        sim = SimulatedCart(
            sim_bus, config.plant, x0_m, period, tuple(d.node_ids),  # type: ignore[arg-type]
            SimDriveConfig(rated_torque_nm=d.rated_torque_nm, profile=d.profile,
                           torque_constant_nm_per_a=d.torque_constant_nm_per_a),
            # the simulated cart has its motors mounted as the configuration says
            mirrored=(d.polarity[0] == "reversed", d.polarity[1] == "reversed"),
        )  # fmt: skip
        stack.callback(sim.close)
        logger = open_log(canlog, stack)
        configure_over_sdo(master_bus, sim, config, logger, progress)
        drives = CanopenDrives(
            master_bus, tuple(d.node_ids), d.units(), d.mode, period,  # type: ignore[arg-type]
            d.master_node_id, d.master_heartbeat_ms / 1000.0, pump=sim.pump, listener=logger,
            drive_heartbeat_timeout_s=heartbeat_timeout_s(config), between=sim.between_cycles,
            follow_grace_cycles=d.max_missed_feedback,
        )  # fmt: skip
        # the drives' clock is the master's cycle time (k·T, jumping over skipped
        # deadlines): a stalled master finds the cart where it rolled meanwhile
        sim.use_time_source(lambda: drives.t_s)
        drives.setup = PairSetup(setups(config), sim)
        backend = Backend(drives, sim.cart, stack, drives, sim)
        if enable_drives:
            start_drives(backend, config)
        return backend
    except BaseException:
        stack.close()
        raise


def _open_real_bus(
    config: Config,
    stack: ExitStack,
    canlog: str | None,
    progress: Callable[[str], None] | None,
    enable_drives: bool,
) -> Backend:
    """The real drives on socketcan (the cart PC), or drives in another process on
    udp_multicast (``dmcd sim-drives``; only inside a private network namespace, where its
    datagrams cannot reach the machine's network: ``dmcd.runtime.multicast``)."""
    d = config.drives
    try:
        bus: can.BusABC
        if d.bus == "udp_multicast":
            from dmcd.runtime.multicast import MulticastRefused, open_multicast_bus

            try:
                bus = open_multicast_bus(d.channel)
            except MulticastRefused as exc:
                raise DriveSetupError(f"cannot open drives.bus udp_multicast: {exc}") from exc
        else:
            try:
                bus = can.Bus(interface=d.bus, channel=d.channel)
            except (OSError, can.CanError, ImportError) as exc:
                raise DriveSetupError(
                    f"cannot open {d.bus} interface {d.channel!r}: {exc} (is it up? ip link "
                    f"set {d.channel} up type can bitrate 1000000)"
                ) from exc
        stack.callback(bus.shutdown)
        logger = open_log(canlog, stack)
        configure_over_sdo(bus, None, config, logger, progress)
        drives = CanopenDrives(
            bus, tuple(d.node_ids), d.units(), d.mode, config.period_s,  # type: ignore[arg-type]
            d.master_node_id, d.master_heartbeat_ms / 1000.0, listener=logger,
            rx_timeout_s=d.rx_timeout_s, drive_heartbeat_timeout_s=heartbeat_timeout_s(config),
            follow_grace_cycles=d.max_missed_feedback,
        )  # fmt: skip
        drives.setup = PairSetup(setups(config))
        backend = Backend(drives, None, stack, drives)
        if enable_drives:
            pacer = start_drives(backend, config)
            assert pacer is not None
            hold(drives, pacer, STARTUP_HOLD_S)  # the caller's first cycle takes over
        return backend
    except BaseException:
        stack.close()
        raise


def ethercat_setups(config: Config) -> list[EcatSetup]:
    """What each EtherCAT slave is set up with, in ``node_ids`` (chain position) order,
    as ``drives.profile`` says (``configure_slave``); the SM watchdog is
    ``drives.heartbeat_timeout_ms``: the drive-side reaction to a dead master, as the
    heartbeat consumer is on CAN."""
    d = config.drives
    units = d.units()
    return [
        EcatSetup(
            position=position,
            abort_connection=d.abort_connection,
            rated_torque_mnm=units.rated_torque_mnm,
            max_torque_permille=units.max_torque_permille(d.torque_max_nm),
            period_us=round(config.period_s * 1e6),
            polarity=POLARITY_REVERSED if polarity == "reversed" else 0,
            watchdog_ms=float(d.heartbeat_timeout_ms),
            sdo_timeout_s=d.sdo_timeout_s,
            profile=d.profile,
            mode=d.mode,
            rated_torque_nm=d.rated_torque_nm,
            current_limit_ma=round(d.current_limit_a * 1000.0),
            product_code=d.product_code or None,
        )
        for position, polarity in zip(d.node_ids, d.polarity, strict=True)
    ]


def _open_ethercat(
    config: Config,
    stack: ExitStack,
    progress: Callable[[str], None] | None,
    enable_drives: bool,
) -> Backend:
    """The slaves on the EtherCAT interface ``drives.channel`` (``node_ids``: chain
    positions), set up over CoE and in OP; enabled unless ``enable_drives`` is False."""
    from dmcd.drives.ethercat_backend import open_chain

    d = config.drives
    setup = ethercat_setups(config)
    bus = open_chain(d.channel, [setup], config.period_s, d.rx_timeout_s, progress)
    stack.callback(bus.close)
    try:
        drives = EthercatDrives(bus, tuple(d.node_ids), d.units(),  # type: ignore[arg-type]
                                follow_grace_cycles=d.max_missed_feedback)  # fmt: skip
        drives.setups = setup
        backend = Backend(drives, None, stack, drives)
        if enable_drives:
            pacer = start_drives(backend, config)
            assert pacer is not None
            hold(drives, pacer, STARTUP_HOLD_S)
        return backend
    except BaseException:
        stack.close()
        raise


def configure_over_sdo(
    bus: can.BusABC,
    sim: SimulatedCart | None,
    config: Config,
    logger: Any,
    progress: Callable[[str], None] | None,
) -> None:
    """SDO set-up of both drives, with canopen's blocking client; simulated drives (if
    any) answer from their own thread meanwhile, and both threads stop afterwards."""
    configure_nodes(bus, setups(config), sim, logger, progress)


def enable(
    drives: CanopenDrives | EthercatDrives,
    max_cycles: int,
    period_s: float,
    pacer: Pacer | None = None,
) -> None:
    """Walk both drives to Operation enabled through the RPDO controlword, zero torque.

    ``pacer`` (a real bus): one cycle per absolute deadline at the period; without one
    (lockstep) the cycles run back to back, as the simulated drives' time is the SYNC's.
    """
    from dmcd.drives import startup

    assert abs(drives.period_s - period_s) < 1e-12
    startup.enable(drives, max_cycles, pacer or Pacer(period_s, None))


def start_drives(backend: Backend, config: Config) -> Pacer | None:
    """Enable an opened backend's drives: back to back in lockstep (simulated drives in
    this process, whose time is the SYNC's), else one cycle per absolute deadline at the
    period (the pacer returned). The master's heartbeat starts with these cycles: the
    caller's own cycles must follow at once (or :func:`hold`)."""
    drives = backend.bus
    if drives is None:
        return None  # the direct backend: nothing to enable
    d = config.drives
    if backend.sim is not None:
        enable(drives, d.enable_timeout_cycles, config.period_s)  # lockstep: not paced
        return None
    sleeper = clock_nanosleep_sleeper() or relative_sleeper(time.monotonic_ns)
    pacer = Pacer(config.period_s, time.monotonic_ns, sleeper)  # the cycle's own sleep
    enable(drives, d.enable_timeout_cycles, config.period_s, pacer)
    return pacer


def hold(drives: CanopenDrives | EthercatDrives, pacer: Pacer, max_s: float) -> StartupKeeper:
    """Start the hold cycles that carry SYNC and heartbeat on ``pacer``'s deadlines until
    the cycle's first ``sync`` (``dmcd.drives.startup``)."""
    keeper = StartupKeeper(drives, pacer, max_s)
    drives.keeper = keeper
    keeper.start()
    return keeper


def heartbeat_timeout_s(config: Config) -> float:
    """How long the master waits for a drive's heartbeat before it calls it lost."""
    return config.drives.drive_heartbeat_ms / 1000.0 * config.supervisor.drive_heartbeat_factor


# -- several axes: the machine's buses ------------------------------------------------------


class AxisLike(Protocol):
    """What ``open_machine`` reads of an axis (``dmcd.schema.AxisConfig``)."""

    @property
    def name(self) -> str: ...

    @property
    def config(self) -> Config: ...


class MachineLike(Protocol):
    """What ``open_machine`` reads of a machine (``dmcd.schema.MachineConfig``)."""

    @property
    def base(self) -> Config: ...

    @property
    def axes(self) -> Sequence[AxisLike]: ...

    @property
    def period_s(self) -> float: ...


class OnChannel(can.Listener):
    """Stamps each logged frame with its bus's number, so one log holds several buses."""

    def __init__(self, log: can.Listener, channel: int) -> None:
        self.log = log
        self.channel = channel

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = self.channel
        self.log.on_message_received(msg)

    def stop(self) -> None:
        pass  # the writer is stopped by the backend's closer


@dataclass
class AxisBackend:
    """One axis's drives and, in simulation, its plant (the truth) and simulated drives."""

    drives: DrivePair
    cart: Cart | None
    sim: SimulatedCart | None


@dataclass
class MachineBus:
    """One CAN bus of the machine, what is on it, and its simulations (lockstep)."""

    name: str  # "virtual vcan0", "socketcan can0"
    canbus: CanBus
    axes: list[str]
    sims: list[SimulatedCart]
    config: Config  # its first axis's: the bus-level keys (master node, heartbeat, ...)


@dataclass
class MachineBackend:
    """The machine's drives: its buses (``DriveBus``) and per axis its ``DrivePair``.

    A cycle: ``for bus in buses: bus.start_cycle(t)``; ``for bus in buses: bus.gather()``;
    per axis ``axes[name].drives.feedback()`` … ``.command(a, b)``."""

    buses: list[DriveBus]
    axes: dict[str, AxisBackend]
    closer: ExitStack
    can_buses: list[MachineBus]
    lockstep: bool  # simulated drives in this process: enabling is not paced
    closed: bool = False
    ecat_buses: list[EthercatBus] = field(default_factory=list)
    enable_cycles: int = 100  # the EtherCAT buses' CiA 402 enable (cycles)

    def report(self) -> dict[str, dict[str, int]]:
        """Per bus (by name), what grew since the last report (between cycles)."""
        grown: dict[str, dict[str, int]] = {}
        for mb in self.can_buses:
            if mb.sims:
                anomalies = mb.canbus.anomalies
                anomalies["sim_malformed_frames"] = sum(s.malformed_frames for s in mb.sims)
                anomalies["sim_unknown_frames"] = sum(s.unknown_frames for s in mb.sims)
                anomalies["sim_handler_errors"] = sum(s.handler_errors for s in mb.sims)
            new = mb.canbus.report()
            if new:
                grown[mb.name] = new
        for eb in self.ecat_buses:
            new = eb.report()
            if new:
                grown[eb.name] = new
        return grown

    def start_drives(self) -> None:
        """Enable every axis's drives, bus by bus, all pairs of a bus together: back to
        back in lockstep; else on absolute deadlines at the period, each bus's hold cycles
        starting as soon as it is enabled (the caller's first cycle takes over all)."""
        for mb in self.can_buses:
            d = mb.config.drives
            period = mb.canbus.period_s
            if self.lockstep:
                startup.enable_bus(mb.canbus, d.enable_timeout_cycles, Pacer(period, None))
                continue
            sleeper = clock_nanosleep_sleeper() or relative_sleeper(time.monotonic_ns)
            pacer = Pacer(period, time.monotonic_ns, sleeper)
            startup.enable_bus(mb.canbus, d.enable_timeout_cycles, pacer)
            keeper = StartupKeeper(BusHold(mb.canbus), pacer, STARTUP_HOLD_S)
            mb.canbus.keeper = keeper
            keeper.start()
        for eb in self.ecat_buses:  # slaves in another process: always paced
            sleeper = clock_nanosleep_sleeper() or relative_sleeper(time.monotonic_ns)
            pacer = Pacer(eb.period_s, time.monotonic_ns, sleeper)
            startup.enable_bus(eb, self.enable_cycles, pacer)
            keeper = StartupKeeper(EthercatHold(eb), pacer, STARTUP_HOLD_S)
            eb.keeper = keeper
            keeper.start()

    def close(self) -> None:
        """Torque off and NMT stop on every bus, then the buses and the log closed."""
        if self.closed:
            return
        self.closed = True
        try:
            for mb in self.can_buses:
                mb.canbus.close()
            for eb in self.ecat_buses:
                eb.close()
            for axis in self.axes.values():
                axis.drives.close()  # the direct pairs; the CAN pairs are closed already
        finally:
            self.closer.close()


def _bus_key(config: Config) -> tuple[str, str]:
    d = config.drives
    return d.bus, d.channel


def open_machine(
    mc: MachineLike,
    canlog: str | None = None,
    progress: Callable[[str], None] | None = None,
    enable_drives: bool = True,
) -> MachineBackend:
    """Every axis's drives, set up (and enabled unless ``enable_drives`` is False: then
    ``start_drives`` right before the first cycle), holding zero torque.

    Axes with the same ``drives.bus`` and ``drives.channel`` share one bus: ``virtual``
    ones one python-can virtual channel (fresh per run and per channel name) with one
    ``SimulatedCart`` per axis on it, each answering only its own nodes, all run in
    lockstep by the bus's ``pump``/``between``; ``socketcan``/``udp_multicast`` ones one
    python-can bus. ``direct`` axes each get a ``DirectDrives`` on a ``DirectBus``.

    ``canlog``: one python-can log for the machine (format by suffix). With more than one
    bus each frame's ``channel`` is its bus's number (0, 1, ... in the order of the axes
    that first name them), as .asc and .blf read it back (an int); .log reads it back as
    ``"can<number>"``; .csv keeps no channel (use .asc, .blf or .log to count frames per
    bus). With one bus the log is exactly ``open_backend``'s (no channel).
    """
    stack = ExitStack()
    try:
        groups: dict[tuple[str, str], list[AxisLike]] = {}
        for axis in mc.axes:
            groups.setdefault(_bus_key(axis.config), []).append(axis)
        can_groups = [(k, v) for k, v in groups.items() if k[0] not in ("direct", "ethercat")]
        ecat_groups = [(k, v) for k, v in groups.items() if k[0] == "ethercat"]
        log = open_log(canlog, stack) if can_groups else None
        axes: dict[str, AxisBackend] = {}
        buses: list[DriveBus] = []
        can_buses: list[MachineBus] = []
        lockstep = False
        for index, (key, members) in enumerate(can_groups):
            listener: can.Listener | None = log
            if log is not None and len(can_groups) > 1:
                listener = OnChannel(log, index)
            mb = _open_can_bus(key, members, mc.period_s, listener, progress, stack)
            lockstep = lockstep or bool(mb.sims)
            can_buses.append(mb)
            buses.append(mb.canbus)
            pairs = mb.canbus.pairs
            for axis, pair in zip(members, pairs, strict=True):
                sim = next((s for s in mb.sims if s.drives[0].node_id == pair.drives[0].node_id),
                           None)  # fmt: skip
                axes[axis.name] = AxisBackend(pair, None if sim is None else sim.cart, sim)
        ecat_buses: list[EthercatBus] = []
        for (_, channel), members in ecat_groups:
            eb = _open_ethercat_bus(channel, members, mc.period_s, progress, stack)
            ecat_buses.append(eb)
            buses.append(eb)
            for axis, epair in zip(members, eb.pairs, strict=True):
                axes[axis.name] = AxisBackend(epair, None, None)
        for axis in mc.axes:
            if axis.config.drives.bus == "direct":
                cfg = axis.config
                direct = DirectDrives(cfg.plant, cfg.daemon.start_position_m, cfg.period_s,
                                      cfg.drives.torque_delay_cycles)  # fmt: skip
                axes[axis.name] = AxisBackend(direct, direct.cart, None)
                buses.append(DirectBus(direct))
        machine = MachineBackend(buses, {a.name: axes[a.name] for a in mc.axes}, stack,
                                 can_buses, lockstep, ecat_buses=ecat_buses)  # fmt: skip
        if ecat_groups:
            machine.enable_cycles = max(a.config.drives.enable_timeout_cycles for _, m in
                                        ecat_groups for a in m)  # fmt: skip
        if enable_drives:
            machine.start_drives()
        return machine
    except BaseException:
        stack.close()
        raise


def _open_can_bus(
    key: tuple[str, str],
    members: Sequence[AxisLike],
    period_s: float,
    listener: can.Listener | None,
    progress: Callable[[str], None] | None,
    stack: ExitStack,
) -> MachineBus:
    """One bus of the machine, its axes' drives set up over SDO one pair after another."""
    kind, channel = key
    first = members[0].config
    name = f"{kind} {channel}"
    for axis in members[1:]:
        a, b = first.drives, axis.config.drives
        for field_name in ("master_node_id", "master_heartbeat_ms"):
            if getattr(a, field_name) != getattr(b, field_name):
                raise ConfigError(
                    f"axes {members[0].name} and {axis.name} share bus {name}: "
                    f"drives.{field_name} must agree ({getattr(a, field_name)} against "
                    f"{getattr(b, field_name)})"
                )
    sims: list[SimulatedCart] = []
    channel_sim: SimulatedChannel | None = None  # the simulated pairs' one bus end
    raw: can.BusABC
    if kind == "virtual":
        # no trailing digits: python-can's log writers read those as a channel number
        unique = f"dmcd-sim-{uuid.uuid4().hex}-{channel}-virtual"
        raw = open_virtual(unique)
        stack.callback(raw.shutdown)
        sim_bus = open_virtual(unique)
        stack.callback(sim_bus.shutdown)
        channel_sim = SimulatedChannel(sim_bus)
        stack.callback(channel_sim.close)
        for axis in members:
            d = axis.config.drives
            sim = SimulatedCart(
                sim_bus, axis.config.plant, axis.config.daemon.start_position_m, period_s,
                tuple(d.node_ids),  # type: ignore[arg-type]
                SimDriveConfig(rated_torque_nm=d.rated_torque_nm, profile=d.profile,
                               torque_constant_nm_per_a=d.torque_constant_nm_per_a),
                mirrored=(d.polarity[0] == "reversed", d.polarity[1] == "reversed"),
                channel=channel_sim,
            )  # fmt: skip
            sims.append(sim)
    elif kind == "udp_multicast":
        from dmcd.runtime.multicast import MulticastRefused, open_multicast_bus

        try:
            raw = open_multicast_bus(channel)
        except MulticastRefused as exc:
            raise DriveSetupError(f"cannot open drives.bus udp_multicast: {exc}") from exc
        stack.callback(raw.shutdown)
    else:
        try:
            raw = can.Bus(interface=kind, channel=channel)
        except (OSError, can.CanError, ImportError) as exc:
            raise DriveSetupError(
                f"cannot open {kind} interface {channel!r}: {exc} (is it up? ip link "
                f"set {channel} up type can bitrate 1000000)"
            ) from exc
        stack.callback(raw.shutdown)
    for axis in members:
        configure_nodes(raw, setups(axis.config), channel_sim, listener, progress)

    d = first.drives
    canbus = CanBus(
        raw, period_s, d.master_node_id, d.master_heartbeat_ms / 1000.0,
        pump=None if channel_sim is None else channel_sim.pump, listener=listener,
        rx_timeout_s=0.0 if sims else max(a.config.drives.rx_timeout_s for a in members),
        between=None if channel_sim is None else channel_sim.between_cycles, name=name,
    )  # fmt: skip
    for axis in members:
        cfg = axis.config
        ad = cfg.drives
        pair = CanopenDrives(
            canbus, tuple(ad.node_ids), ad.units(), ad.mode, period_s,  # type: ignore[arg-type]
            d.master_node_id, d.master_heartbeat_ms / 1000.0,
            drive_heartbeat_timeout_s=heartbeat_timeout_s(cfg),
            follow_grace_cycles=ad.max_missed_feedback,
        )  # fmt: skip
        pair.setup = PairSetup(setups(cfg), channel_sim)
    for sim in sims:
        # the drives' clock is the master's cycle time: a stalled master finds every
        # cart where it rolled meanwhile
        sim.use_time_source(lambda: canbus.t_s)
    return MachineBus(name, canbus, [a.name for a in members], sims, first)


def _open_ethercat_bus(
    channel: str,
    members: Sequence[AxisLike],
    period_s: float,
    progress: Callable[[str], None] | None,
    stack: ExitStack,
) -> EthercatBus:
    """One EtherCAT interface of the machine: every slave of its axes set up (each axis's
    ``drives.node_ids`` are its slaves' chain positions, 1 next to the master), in OP."""
    from dmcd.drives.ethercat_backend import open_chain

    setups = [ethercat_setups(a.config) for a in members]
    rx_timeout_s = max(a.config.drives.rx_timeout_s for a in members)
    bus = open_chain(channel, setups, period_s, rx_timeout_s, progress)
    stack.callback(bus.close)
    for axis, setup in zip(members, setups, strict=True):
        ad = axis.config.drives
        pair = EthercatDrives(bus, tuple(ad.node_ids), ad.units(),  # type: ignore[arg-type]
                              follow_grace_cycles=ad.max_missed_feedback)  # fmt: skip
        pair.setups = setup
    return bus
