"""``dmcd simulate``: one closed-loop move on the simulated cart, in lockstep.

Prints a summary (or ``--json``), writes one CSV row per cycle and plots like the seed's
Figures 2 and 6. ``--set dotted.path=value`` overrides any configuration value.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from dmcd import plotting
from dmcd.cli.common import (
    EXIT_OK,
    NEGATIVE_NUMBER,
    PLOT_SUFFIXES,
    add_config_options,
    check_output,
    finite_float,
    load_config,
)
from dmcd.errors import ConfigError, PlanningError
from dmcd.runtime.scenarios import SCENARIOS
from dmcd.runtime.simulate import SimulationResult, simulate

CANLOG_SUFFIXES = (".asc", ".blf", ".log")


def add_simulate_parser(commands: Any) -> None:
    """Register ``dmcd simulate``."""
    p = commands.add_parser(
        "simulate",
        help="run one closed-loop move on the simulated cart (lockstep)",
        description=(
            "Simulate the controller on the reference cart (backlash, friction, saturation, "
            "quantisation) for one planned move, in simulated time. Errors are judged on the "
            "plant's true cart position."
        ),
    )
    p._negative_number_matcher = NEGATIVE_NUMBER
    add_config_options(p, "split.eps_bw=0")
    p.add_argument(
        "--scenario",
        choices=sorted(SCENARIOS),
        metavar="NAME",
        help="a named scenario of the README, one of: "
        + ", ".join(sorted(SCENARIOS))
        + " (its move and --set overrides; --move, --from and --set still apply on top)",
    )
    p.add_argument(
        "--move", dest="x1", type=finite_float, metavar="X1",
        help="target position in m (required unless --scenario gives one)",
    )  # fmt: skip
    p.add_argument(
        "--from",
        dest="x0",
        type=finite_float,
        metavar="X0",
        help="start position in m (default 0.05)",
    )
    p.add_argument(
        "--duration", type=finite_float, metavar="S",
        help="simulated time in s (default: the move + simulation.after_move_s)",
    )  # fmt: skip
    p.add_argument(
        "--bus",
        choices=("virtual", "direct"),
        help="virtual: simulated EPOS3 drives on a python-can virtual CAN bus (the default, "
        "drives.bus); direct: the plant in memory, no bus",
    )
    p.add_argument(
        "--canlog",
        type=Path,
        metavar="FILE",
        help="record the CAN traffic with python-can's logger (.asc, .blf or .log)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object of figures")
    p.add_argument("--csv", type=Path, metavar="FILE", help="write one row per cycle")
    p.add_argument(
        "--plot", type=Path, metavar="FILE.png",
        help="plot x, v, a against references and both torques",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    p.set_defaults(handler=run_simulate, command_parser=p)


def run_simulate(args: argparse.Namespace) -> int:
    check_output("--csv", args.csv)
    check_output("--canlog", args.canlog, CANLOG_SUFFIXES)
    check_output("--plot", args.plot, PLOT_SUFFIXES)
    if args.plot is not None:
        plotting.require_matplotlib()
    scenario = SCENARIOS[args.scenario] if args.scenario else None
    x1 = args.x1 if args.x1 is not None else (scenario.x1_m if scenario else None)
    if x1 is None:
        raise ConfigError("--move X1 is required (or a --scenario that gives the move)")
    x0 = args.x0 if args.x0 is not None else (scenario.x0_m if scenario else 0.05)
    preset = list(scenario.overrides) if scenario else []
    bus = [f"drives.bus={args.bus}"] if args.bus else []
    config = load_config(args.config, preset + args.overrides + bus)
    started = time.perf_counter()
    show = not args.quiet and sys.stderr.isatty()

    def progress(done: int) -> None:
        if done % 5000 == 0:
            print(f"\rsimulated {done * config.period_s:8.1f} s", end="", file=sys.stderr)

    try:
        result = simulate(
            config, x1, x0, args.duration, progress if show else None,
            str(args.canlog) if args.canlog is not None else None,
        )  # fmt: skip
    except PlanningError as exc:
        raise ConfigError(str(exc)) from exc
    if show:
        print("\r", end="", file=sys.stderr)
    wall_s = time.perf_counter() - started
    if args.csv is not None:
        write_csv(args.csv, result)
    if args.plot is not None:
        try:
            plotting.plot_simulation(result, args.plot)
        except OSError as exc:
            raise ConfigError(f"--plot {str(args.plot)!r}: {exc.strerror or exc}") from exc
    if args.json:
        print(json.dumps(clean(result.metrics), allow_nan=False))
        return EXIT_OK
    print(summary(result, wall_s))
    for path in (args.csv, args.plot, args.canlog):
        if path is not None:
            print(f"wrote            {path}")
    return EXIT_OK


def clean(metrics: dict[str, Any]) -> dict[str, Any]:
    """JSON-safe figures: a non-finite float becomes null."""
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v)
        for k, v in metrics.items()
    }


def write_csv(path: Path, result: SimulationResult) -> None:
    try:
        with path.open("w", newline="") as out:
            writer = csv.writer(out)
            writer.writerow(result.columns)
            writer.writerows(result.rows)
    except OSError as exc:
        raise ConfigError(f"--csv {str(path)!r}: {exc.strerror or exc}") from exc


def summary(result: SimulationResult, wall_s: float) -> str:
    m = result.metrics
    settle = m["settle_time"]
    um = 1e6
    lines = [
        f"move             {result.x0_m:g} m -> {result.x1_m:g} m, "
        f"trajectory {m['duration']:.4f} s",
        "settle time      "
        + ("never (within the run)" if settle is None else f"{settle:.4f} s after the move"),
        f"final error      {m['final_error'] * um:+.3f} µm (true position)",
        f"standstill rms   {m['rms_error_standstill'] * um:.3f} µm over the last window",
        f"max following    {m['max_following_error'] * um:.1f} µm",
        f"overshoot        {m['overshoot'] * um:.3f} µm",
        f"energy ∫τ²dt     {m['energy']:.6g} N²m²s",
        f"peak torque      {m['peak_torque']:.4f} N·m",
        f"cycles           {m['cycles']} ({m['simulated_s'] / wall_s:.1f}× real time)",
    ]
    if m.get("bus") == "virtual":
        anomalies = m.get("bus_anomalies") or {}
        lines.append(
            "bus              virtual CAN, two simulated EPOS3; "
            + (", ".join(f"{k} {v}" for k, v in anomalies.items()) or "no anomalies")
            + f", {m.get('missed_feedback', 0)} missed feedback"
        )
    else:
        lines.append("bus              direct (the plant in memory)")
    return "\n".join(lines)
