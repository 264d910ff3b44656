"""``dmcd run``: the daemon (embedded default: two simulated EPOS3 drives, in real time)."""

from __future__ import annotations

import argparse
from typing import Any

from dmcd.cli.common import add_config_options


def add_run_parser(commands: Any) -> None:
    p = commands.add_parser(
        "run",
        help="run the controller daemon (default: simulated drives on a virtual bus)",
        description=(
            "Run the real-time controller and its command socket (JSON-RPC 2.0, one request "
            "per line). With no --config it runs the embedded default: two simulated EPOS3 "
            "drives on a virtual CAN bus in this process, in real time. A configuration with "
            "axes: runs a machine of several axes (config/sim-3axis.yaml: three simulated "
            "pairs on two virtual buses)."
        ),
    )
    add_config_options(p)
    p.add_argument("--socket", metavar="PATH", help="the command socket (default: see README)")
    p.set_defaults(handler=run_daemon, command_parser=p)


def run_daemon(args: argparse.Namespace) -> int:
    from dmcd import logs
    from dmcd.machine_config import load_machine
    from dmcd.server.daemon import Daemon

    logs.configure()
    try:
        machine = load_machine(args.config, args.overrides)
        logs.set_queue_lines(machine.base.daemon.log_queue_lines)
        return Daemon(machine, args.socket).run()
    finally:  # the last lines (drives disabled) out, unless nobody reads stderr
        logs.flush(2.0)
