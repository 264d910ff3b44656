"""``dmcd sim-drives``: the two simulated EPOS3 drives as a process of their own.

On python-can's ``udp_multicast`` (``--bus udp_multicast --channel GROUP``, an IPv4
multicast group; opened only inside a private network namespace, see
``dmcd.runtime.multicast``) the drives outlive the master, as real drives do. Their time
is the wall clock (``SimulatedCart(time_source=...)``): each SYNC advances the plant and
the drives by the whole periods elapsed since the last advance, reckoned from the kernel's
receive stamp of the SYNC (when the master sent it, however late this process reads it),
and while the master is silent (no SYNC for two periods: stalled, or dead) ``idle_tick``
does the same every period, by time.time(). So the cart rolls on under the last torques
through a stall of the master, and a dead master's heartbeat is missed and 0x6007 takes
the torque off.

One JSON line per event on stdout (``event``, ``wall`` = time.time()): ``ready``;
``emcy`` for each EMCY a drive sends (``node``, ``code``, and the delay since the last
frame and the last heartbeat received from the master, both by the kernel's receive
time); ``heartbeat_lost`` and ``torque_zero`` once each; ``state`` on SIGUSR1 (the true
cart position and speed, torques, CiA 402 states); ``stopped`` at the end (SIGTERM/SIGINT).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from typing import Any

from dmcd.cli.common import add_config_options, load_config

COB_EMCY_FIRST, COB_EMCY_LAST = 0x081, 0x0FF  # EMCY: 0x080 + node id 1..127


def add_sim_parser(commands: Any) -> None:
    p = commands.add_parser(
        "sim-drives",
        help="run the two simulated EPOS3 drives as their own process on udp_multicast",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("--bus", choices=("udp_multicast", "ethercat"), default="udp_multicast",
                   help="the bus: udp_multicast (CANopen), or ethercat (two EtherCAT slaves "
                   "behind a raw socket); both inside a private network namespace")  # fmt: skip
    p.add_argument("--channel", required=True, metavar="GROUP|IFNAME",
                   help="udp_multicast: the IPv4 multicast group of the master, e.g. "
                   "239.74.163.2; ethercat: the interface (a veth peer)")  # fmt: skip
    add_config_options(p)
    p.add_argument("--from", dest="x0", type=float, default=0.0, metavar="X0",
                   help="the cart's start position in m (default 0)")  # fmt: skip
    p.add_argument("--fifo-priority", type=int, default=0, metavar="N",
                   help="SCHED_FIFO priority of the drives (1..99; default 0: normal "
                   "scheduling); below the master's (daemon.fifo_priority)")  # fmt: skip
    p.set_defaults(handler=run_sim_drives, command_parser=p)


def emit(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, "wall": time.time(), **fields}), flush=True)


def run_sim_drives(args: argparse.Namespace) -> int:
    if args.bus == "ethercat":
        from dmcd.cli.sim_ethercat import run_ethercat_drives

        return run_ethercat_drives(args)
    import can

    from dmcd.errors import ConfigError
    from dmcd.runtime import rt
    from dmcd.runtime.multicast import check_group, open_multicast_bus
    from dmcd.sim import SimDriveConfig, SimulatedCart

    reason = check_group(args.channel)
    if reason:
        raise ConfigError(f"--channel {reason}")
    if not 0 <= args.fifo_priority <= 99:
        raise ConfigError(f"--fifo-priority must be in 0..99, got {args.fifo_priority}")
    config = load_config(args.config, args.overrides)
    d = config.drives
    period = config.period_s
    master_heartbeat_cob = 0x700 + d.master_node_id
    bus = open_multicast_bus(args.channel)
    if args.fifo_priority:
        for warning in (rt.set_fifo(args.fifo_priority), rt.set_timer_slack()):
            if warning:
                print(f"dmcd sim-drives: {warning}", file=sys.stderr)
    # the drives' time: the kernel's receive stamp of the frame in hand (a SYNC's is when
    # the master sent it, to a few µs, however late this process reads it), time.time()
    # between frames: both CLOCK_REALTIME (a step of the system clock would jump the plant)
    now_s = [time.time()]
    last_frame_wall = last_heartbeat_wall = time.time()  # kernel receive times (wall clock)
    sent_emcy: list[tuple[float, int, bytes]] = []
    send = bus.send

    def tapped_send(msg: can.Message, timeout: float | None = None) -> None:
        send(msg, timeout)
        if COB_EMCY_FIRST <= msg.arbitration_id <= COB_EMCY_LAST:  # reported after the frame
            sent_emcy.append((time.time(), msg.arbitration_id - 0x080, bytes(msg.data)))

    # before the drives are made: their network binds the bus's send once
    bus.send = tapped_send  # type: ignore[method-assign]
    sim = SimulatedCart(
        bus, config.plant, args.x0, period, tuple(d.node_ids),  # type: ignore[arg-type]
        SimDriveConfig(rated_torque_nm=d.rated_torque_nm, profile=d.profile,
                       torque_constant_nm_per_a=d.torque_constant_nm_per_a),
        time_source=lambda: now_s[0],  # each SYNC and idle tick: the periods elapsed
        # the simulated cart has its motors mounted as the configuration says
        mirrored=(d.polarity[0] == "reversed", d.polarity[1] == "reversed"),
    )  # fmt: skip
    sim.wall_clock_syncs = True  # each SYNC a deadline of the master's, stamped by the kernel
    stop = False
    state_asked = False

    def on_signal(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True

    def on_state(signum: int, frame: Any) -> None:
        nonlocal state_asked
        state_asked = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    signal.signal(signal.SIGUSR1, on_state)
    emit("ready", channel=args.channel, nodes=list(d.node_ids), period_s=period)
    next_idle = time.monotonic() + 2 * period
    heartbeat_lost_seen = False
    torque_zero_seen = False
    try:

        def take(msg: can.Message) -> bool:
            """Process one of the master's frames at its kernel stamp; True: SYNC/heartbeat."""
            nonlocal last_frame_wall, last_heartbeat_wall
            syncs = sim.clock.syncs
            now_s[0] = msg.timestamp
            sim.handle(msg)
            last_frame_wall = msg.timestamp  # every frame here is the master's: ours are
            if msg.arbitration_id == master_heartbeat_cob:  # filtered out by the bus
                last_heartbeat_wall = msg.timestamp
            return sim.clock.syncs != syncs or msg.arbitration_id == master_heartbeat_cob

        while not stop:
            msg = bus.recv(timeout=period)
            now = time.monotonic()
            if msg is not None and take(msg):
                next_idle = now + 2 * period
            if now >= next_idle:
                # this process itself may have been descheduled: the frames that queued
                # meanwhile come first, each at its own stamp (with their RPDOs' torques),
                # before the wall clock says the master went silent
                # (the wall time first: a frame stamped before it is already queued, so
                # no SYNC is latched after the plant was moved on past its stamp)
                wall = time.time()
                alive = False
                while (queued := bus.recv(timeout=0.0)) is not None:
                    alive = take(queued) or alive
                if alive:
                    next_idle = time.monotonic() + 2 * period
                else:  # the master is silent: time goes on by the wall clock
                    now_s[0] = wall
                    sim.idle_tick()  # the periods elapsed up to then
                    next_idle = now + period
            while sent_emcy:
                wall, node, data = sent_emcy.pop(0)
                emit("emcy", node=node, code=int.from_bytes(data[:2], "little"),
                     error_register=data[2] if len(data) > 2 else 0, sent_wall=wall,
                     after_last_master_frame_s=wall - last_frame_wall,
                     after_last_master_heartbeat_s=wall - last_heartbeat_wall)  # fmt: skip
            if not heartbeat_lost_seen and any(dr.error_register & 0x10 for dr in sim.drives):
                heartbeat_lost_seen = True  # bit 4: communication (the master's heartbeat)
                emit("heartbeat_lost", after_last_master_frame_s=time.time() - last_frame_wall)
            if (
                heartbeat_lost_seen
                and not torque_zero_seen
                and all(dr.torque_nm == 0.0 for dr in sim.drives)
            ):
                torque_zero_seen = True
                emit("torque_zero", after_last_master_frame_s=time.time() - last_frame_wall,
                     states=[dr.state.name for dr in sim.drives],
                     cart_velocity_m_s=sim.cart.v_m_s)  # fmt: skip
            if state_asked:
                state_asked = False
                cart = sim.cart
                emit("state", x_m=cart.x_m, v_m_s=cart.v_m_s, sim_time_s=sim.clock.time_s,
                     syncs=sim.clock.syncs, skipped_periods=sim.skipped_periods,
                     torques_nm=[dr.torque_nm for dr in sim.drives],
                     states=[dr.state.name for dr in sim.drives],
                     unknown_frames=sim.unknown_frames, malformed_frames=sim.malformed_frames,
                     handler_errors=sim.handler_errors)  # fmt: skip
    finally:
        sim.close()
        bus.shutdown()
        emit("stopped")
    return 0
