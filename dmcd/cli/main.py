"""The ``dmcd`` command line: the imperative shell around the planner, simulator and daemon.

Subcommands register themselves in ``COMMANDS``: ``plan``, ``simulate`` and ``run``. Every
bad argument ends in exit status 2 with a message naming the argument; arguments and
output paths are checked before any output is written. Run it as ``dmcd`` or
``python -m dmcd.cli`` (the package's ``__main__``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dmcd import __version__, plotting
from dmcd.cli.common import (
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_USAGE,
    NEGATIVE_NUMBER,
    PLOT_SUFFIXES,
    check_output,
    exit_status,
    finite_float,
)
from dmcd.errors import ConfigError, DmcdError, PlanningError
from dmcd.trajectory import PROFILES, Limits, Trajectory, plan, plan_from_state

MAX_SAMPLES = 1_000_000
CSV_DEFAULT_SAMPLES = 1000

FIG3 = {"x0": 0.05, "x1": 0.10, "vmax": 0.04, "amax": 0.02, "jmax": 0.03, "smax": 0.1}
"""The seed's Figure 3 move in SI (docs/model.md §3, §6): the defaults of ``dmcd plan``."""

OPTION_OF_FIELD = {
    "state.x": "--from",
    "state.v": "--v0",
    "state.a": "--a0",
    "state.j": "--j0",
    "x0": "--from",
    "x1": "--to",
    "vmax": "--vmax",
    "amax": "--amax",
    "jmax": "--jmax",
    "smax": "--smax",
    "profile": "--profile",
}
"""Planner field names (as in PlanningError messages) -> the option a user typed."""

Handler = Callable[[argparse.Namespace], int]


def sample_count(text: str) -> int:
    """An argparse type for ``--samples``: an integer in [2, MAX_SAMPLES]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 2 <= value <= MAX_SAMPLES:
        raise argparse.ArgumentTypeError(
            f"must be in [2, {MAX_SAMPLES}] (both ends of the move are sampled), got {value}"
        )
    return value


def option_message(error: PlanningError) -> str:
    """A planner error's message with its field names replaced by the CLI options."""
    pattern = r"\b(" + "|".join(re.escape(field) for field in OPTION_OF_FIELD) + r")\b"
    return re.sub(pattern, lambda m: OPTION_OF_FIELD[m.group(1)], str(error))


def add_plan_parser(commands: Any) -> None:
    """Register ``dmcd plan``."""
    p = commands.add_parser(
        "plan",
        help="plan a move to rest (from rest or a moving state) and print, save or plot it",
        description=(
            "Plan a move of the cart to rest at --to under velocity, acceleration, jerk and "
            "snap bounds (SI units), from rest or from a moving state (--v0, --a0, --j0). "
            "The defaults are the seed's Figure 3 move."
        ),
    )
    # argparse (3.11) reads "-1e-3" as an option, not a number: widen its number pattern
    p._negative_number_matcher = NEGATIVE_NUMBER
    moves = p.add_argument_group("move (SI units; defaults: the seed's Figure 3 move)")
    for field, unit, label in (
        ("x0", "m", "start position"),
        ("x1", "m", "target position"),
        ("vmax", "m/s", "velocity bound"),
        ("amax", "m/s^2", "acceleration bound"),
        ("jmax", "m/s^3", "jerk bound"),
        ("smax", "m/s^4", "snap bound"),
    ):
        option = OPTION_OF_FIELD[field]
        moves.add_argument(
            option,
            dest=field,
            type=finite_float,
            default=FIG3[field],
            metavar="X" if field in ("x0", "x1") else "V",
            help=f"{label} in {unit} (default {FIG3[field]:g})",
        )
    start = p.add_argument_group(
        "moving start (SI units; default 0: from rest; needs --profile optimal)"
    )
    for option, unit, label in (
        ("--v0", "m/s", "start velocity"),
        ("--a0", "m/s^2", "start acceleration"),
        ("--j0", "m/s^3", "start jerk"),
    ):
        start.add_argument(
            option,
            dest=option[2:],
            type=finite_float,
            default=0.0,
            metavar="V",
            help=f"{label} in {unit}, finite (default 0)",
        )
    p.add_argument(
        "--profile",
        choices=PROFILES,
        default="optimal",
        help="optimal: time-optimal (default); seed: the seed's nested profile (up to 15 segments)",
    )
    p.add_argument(
        "--samples",
        type=sample_count,
        metavar="N",
        help="N >= 2 samples evenly spaced over [0, duration], both ends included",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument(
        "--csv",
        type=Path,
        metavar="FILE",
        help=f"write t,x,v,a,j,s rows (--samples N, default {CSV_DEFAULT_SAMPLES})",
    )
    p.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="plot x, v, a, j, s against time with the bounds (needs dmcd[plot])",
    )
    p.set_defaults(handler=run_plan, command_parser=p)


def add_simulate(commands: Any) -> None:
    """Register ``dmcd simulate`` (its own module: it pulls in the control stack)."""
    from dmcd.cli.simulate import add_simulate_parser

    add_simulate_parser(commands)


def add_run(commands: Any) -> None:
    """Register ``dmcd run`` (the daemon)."""
    from dmcd.cli.run import add_run_parser

    add_run_parser(commands)


def add_sim(commands: Any) -> None:
    """Register ``dmcd sim-drives`` (the simulated drives as their own process)."""
    from dmcd.cli.sim import add_sim_parser

    add_sim_parser(commands)


def add_identify(commands: Any) -> None:
    """Register ``dmcd identify`` (a test motion on the cart, its plant values)."""
    from dmcd.cli.identify import add_identify_parser

    add_identify_parser(commands)


COMMANDS: tuple[Callable[[Any], None], ...] = (
    add_plan_parser, add_simulate, add_run, add_sim, add_identify
)  # fmt: skip
"""One registration function per subcommand (``bench`` comes later)."""


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="dmcd",
        description="dmcd: controller daemon for a dual-motor cart (plan, simulate, run).",
    )
    parser.add_argument("--version", action="version", version=f"dmcd {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in COMMANDS:
        register(commands)
    return parser


def sample_times(duration: float, n: int) -> list[float]:
    """``n`` >= 2 times evenly spaced over [0, duration] (s), both ends exact."""
    return [duration * i / (n - 1) for i in range(n - 1)] + [duration]


def sample_rows(traj: Trajectory, n: int) -> list[tuple[float, float, float, float, float, float]]:
    """Rows (t, x, v, a, j, s) at ``n`` evenly spaced times."""
    return [(t, *traj.sample(t), traj.sample_snap(t)) for t in sample_times(traj.duration, n)]


def critical_times(traj: Trajectory) -> list[float]:
    """Segment ends and interior zeros of a and j: where |v|, |a|, |j| peak."""
    times = [0.0]
    for seg in traj.segments:
        s, j, a, d = seg.snap, seg.j0, seg.a0, seg.duration
        taus = [d]
        if s != 0.0:
            taus.append(-j / s)
            disc = j * j - 2.0 * s * a
            if disc >= 0.0:
                root = math.sqrt(disc)
                taus += [(-j + root) / s, (-j - root) / s]
        elif j != 0.0:
            taus.append(-a / j)
        times += [seg.t0 + tau for tau in taus if 0.0 < tau <= d]
    return times


def peaks(traj: Trajectory) -> tuple[float, float, float, float]:
    """Exact peak |v| (m/s), |a| (m/s^2), |j| (m/s^3) and |s| (m/s^4) over the move."""
    states = [traj.sample(t) for t in critical_times(traj)]
    snap = max((abs(seg.snap) for seg in traj.segments), default=0.0)
    v, a, j = (max(abs(st[k]) for st in states) for k in (1, 2, 3))
    return v, a, j, snap


def plan_json(traj: Trajectory, n: int | None) -> str:
    """The ``--json`` document: profile, start state, duration, segments, optional samples."""
    doc: dict[str, Any] = {
        "profile": traj.profile,
        "start": [c + 0.0 for c in traj.start],  # [x0, v0, a0, j0]; + 0.0: no -0.0
        "duration": traj.duration,
        "segments": [  # snap + 0.0 prints -0.0 as 0.0
            {"t0": seg.t0, "duration": seg.duration, "snap": seg.snap + 0.0}
            for seg in traj.segments
        ],
    }
    if n is not None:
        doc["samples"] = [[t, *traj.sample(t)] for t in sample_times(traj.duration, n)]
    return json.dumps(doc, allow_nan=False)


def plan_summary(traj: Trajectory, limits: Limits, seed: Trajectory | None) -> str:
    """A few lines for people: the move, its duration, and the peaks against the bounds."""
    x0, x1 = traj.start[0], traj.end[0]
    _x, v0, a0, j0 = traj.start
    lines = [f"profile   {traj.profile}"]
    if v0 != 0.0 or a0 != 0.0 or j0 != 0.0:
        lines.append(f"start     moving: x {x0:g} m, v {v0:g} m/s, a {a0:g} m/s^2, j {j0:g} m/s^3")
    lines += [
        f"move      {x0:g} m -> {x1:g} m (distance {x1 - x0:g} m)",
        f"duration  {traj.duration:.6f} s in {len(traj.segments)} segments",
    ]
    if seed is not None:
        saved = 100.0 * (1.0 - traj.duration / seed.duration) if seed.duration > 0 else 0.0
        lines.append(f"seed      {seed.duration:.6f} s (optimal saves {saved:.2f} %)")
    for label, unit, peak, bound in zip(
        ("v", "a", "j", "s"),
        ("m/s", "m/s^2", "m/s^3", "m/s^4"),
        peaks(traj),
        limits.as_tuple(),
        strict=True,
    ):
        lines.append(
            f"peak |{label}|  {peak:.6g} {unit} of {bound:g} ({100.0 * peak / bound:.1f} %)"
        )
    return "\n".join(lines)


def write_csv(path: Path, traj: Trajectory, n: int) -> None:
    """Write ``n`` rows t,x,v,a,j,s (SI) to ``path``."""
    try:
        with path.open("w", newline="") as out:
            writer = csv.writer(out)
            writer.writerow(("t", "x", "v", "a", "j", "s"))
            writer.writerows(sample_rows(traj, n))
    except OSError as exc:
        raise ConfigError(f"--csv {str(path)!r}: {exc.strerror or exc}") from exc


def write_plot(path: Path, traj: Trajectory, limits: Limits) -> None:
    """Draw the plot to ``path`` (matplotlib is imported only then)."""
    try:
        plotting.plot_trajectory(traj, limits, path)
    except OSError as exc:
        raise ConfigError(f"--plot {str(path)!r}: {exc.strerror or exc}") from exc


def run_plan(args: argparse.Namespace) -> int:
    """``dmcd plan``: validate, plan, then print, write and plot."""
    check_output("--csv", args.csv)
    check_output("--plot", args.plot, PLOT_SUFFIXES)
    if args.plot is not None:
        plotting.require_matplotlib()
    moving = args.v0 != 0.0 or args.a0 != 0.0 or args.j0 != 0.0
    if moving and args.profile == "seed":
        raise ConfigError(
            "--profile seed plans rest to rest only: it cannot start from a moving state "
            f"(--v0 {args.v0:g} --a0 {args.a0:g} --j0 {args.j0:g}); use --profile optimal "
            "or leave --v0, --a0 and --j0 at 0"
        )
    try:
        limits = Limits(args.vmax, args.amax, args.jmax, args.smax)
        seed: Trajectory | None
        if moving:
            # from rest `plan` stays the planner, so from-rest output is unchanged
            traj = plan_from_state((args.x0, args.v0, args.a0, args.j0), args.x1, limits)
            seed = None
        else:
            traj = plan(args.x0, args.x1, limits, profile=args.profile)
            seed = (
                plan(args.x0, args.x1, limits, profile="seed")
                if args.profile == "optimal"
                else None
            )
    except PlanningError as exc:
        raise ConfigError(option_message(exc)) from exc
    if args.csv is not None:
        write_csv(args.csv, traj, args.samples or CSV_DEFAULT_SAMPLES)
    if args.plot is not None:
        write_plot(args.plot, traj, limits)
    if args.json:
        print(plan_json(traj, args.samples))
        return EXIT_OK
    print(plan_summary(traj, limits, seed))
    for path in (args.csv, args.plot):
        if path is not None:
            print(f"wrote     {path}")
    return EXIT_OK


def fail(parser: argparse.ArgumentParser, message: str) -> int:
    """Print ``message`` the way argparse prints its errors; return the usage status."""
    parser.print_usage(sys.stderr)
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dmcd``; returns the exit status (0 ok, 1 failure, 2 bad usage)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exit_status(exc)
    handler: Handler = args.handler
    command_parser: argparse.ArgumentParser = args.command_parser
    try:
        return handler(args)
    except ConfigError as exc:
        return fail(command_parser, str(exc))
    except DmcdError as exc:
        print(f"{command_parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
