"""``dmcd sim-drives``: the two simulated EPOS3 drives as a process of their own.

On a python-can-remote bus (``--bus remote --channel ws://HOST:PORT/``) the drives outlive
the daemon, as real drives do: SYNCs from the master drive their clock; when SYNCs stop,
wall-clock periods go on (``SimulatedCart.idle_tick``), so a dead master's heartbeat is
missed and 0x6007 takes the torque off. One JSON line per event on stdout.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any


def add_sim_parser(commands: Any) -> None:
    p = commands.add_parser(
        "sim-drives",
        help="run the two simulated EPOS3 drives as their own process on a remote bus",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("--bus", choices=("remote",), default="remote", help="the bus (remote)")
    p.add_argument("--channel", required=True, metavar="URL",
                   help="python-can-remote server, e.g. ws://127.0.0.1:54701/")  # fmt: skip
    p.add_argument("--config", type=Path, metavar="FILE", help="YAML configuration file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--from", dest="x0", type=float, default=0.0, metavar="X0",
                   help="the cart's start position in m (default 0)")  # fmt: skip
    p.set_defaults(handler=run_sim_drives, command_parser=p)


def emit(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, "wall": time.time(), **fields}), flush=True)


def run_sim_drives(args: argparse.Namespace) -> int:
    import can

    from dmcd.sim import SimDriveConfig, SimulatedCart
    from dmcd.simulate_cli import load_config

    config = load_config(args.config, args.overrides)
    d = config.drives
    period = config.period_s
    bus = can.Bus(channel=args.channel, interface="remote")
    sim = SimulatedCart(
        bus, config.plant, args.x0, period, tuple(d.node_ids),  # type: ignore[arg-type]
        SimDriveConfig(rated_torque_nm=d.rated_torque_nm,
                       torque_constant_nm_per_a=d.torque_constant_nm_per_a),
    )  # fmt: skip
    stop = False

    def on_signal(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    emit("ready", channel=args.channel, nodes=list(d.node_ids))
    last_frame = time.monotonic()
    next_idle = last_frame + 2 * period
    heartbeat_lost_seen = False
    torque_zero_seen = False
    try:
        while not stop:
            msg = bus.recv(timeout=period)
            now = time.monotonic()
            if msg is not None:
                syncs = sim.clock.syncs
                sim.handle(msg)
                if sim.clock.syncs != syncs or msg.arbitration_id == 0x700 + d.master_node_id:
                    last_frame = now
                    next_idle = now + 2 * period
            while now >= next_idle:  # the master is silent: time goes on by the wall clock
                sim.idle_tick()
                next_idle += period
            if not heartbeat_lost_seen and any(dr.error_register & 0x10 for dr in sim.drives):
                heartbeat_lost_seen = True  # bit 4: communication (the master's heartbeat)
                emit("heartbeat_lost", after_last_master_frame_s=now - last_frame)
            if (
                heartbeat_lost_seen
                and not torque_zero_seen
                and all(dr.torque_nm == 0.0 for dr in sim.drives)
            ):
                torque_zero_seen = True
                emit("torque_zero", after_last_master_frame_s=now - last_frame,
                     states=[dr.state.name for dr in sim.drives],
                     cart_velocity_m_s=sim.cart.v_m_s)  # fmt: skip
    finally:
        sim.close()
        bus.shutdown()
        emit("stopped")
    return 0


if __name__ == "__main__":
    from dmcd.cli import main

    sys.exit(main(["sim-drives", *sys.argv[1:]]))
